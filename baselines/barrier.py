"""A collision barrier energy between pairs of agents (docs/theory.md §11).

For a pair at distance r = |q_i − q_j|, with collision radius r_c and range R > r_c,

    Φ(r) = (k/2) (1/(r − r_c) − 1/(R − r_c))²   for r_c < r < R,      Φ(r) = 0 for r ≥ R,

C¹ at R and unbounded as r → r_c. Its force on agent i is −∂Φ/∂q_i = −Φ'(r) n_ij with
n_ij = (q_i − q_j)/r (repulsive: Φ' ≤ 0); agent j gets the opposite. Damping along the line of
approach, −b min(ṙ, 0) n_ij with ṙ = n_ijᵀ(q̇_i − q̇_j), only dissipates. Added to the closed
loop, V = H^cl + Σ_pairs Φ is non-increasing in continuous time, so every pair keeps
r(t) ≥ r_min(V(0)) (:meth:`Barrier.min_distance`).

Functions are batched over leading axes; relative vectors are ``(..., d)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Array = np.ndarray


def _positive(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise TypeError(f"Barrier {name} must be a number, got {value!r}")
    x = float(value)
    if not (math.isfinite(x) and x > 0):
        raise ValueError(f"Barrier {name} must be finite and > 0, got {value!r}")
    return x


@dataclass(frozen=True)
class Barrier:
    """The pair potential Φ of the module docstring.

    Args:
        radius: collision radius r_c [m] (the env's ``collision_radius``).
        range: R [m], the distance from which Φ acts; R > r_c.
        gain: k [J·m²].
        damping: b [N·s/m] of the damping along the line of approach (≥ 0).
    """

    radius: float = 0.05
    range: float = 0.5
    gain: float = 0.1
    damping: float = 1.0

    def __post_init__(self) -> None:
        _positive("radius", self.radius)
        _positive("range", self.range)
        _positive("gain", self.gain)
        if isinstance(self.damping, bool) or not (
            isinstance(self.damping, int | float | np.integer | np.floating)
            and math.isfinite(self.damping)
            and self.damping >= 0
        ):
            raise ValueError(f"Barrier damping must be finite and ≥ 0, got {self.damping!r}")
        if not self.range > self.radius:
            raise ValueError(
                f"Barrier range R = {self.range} must exceed the collision radius "
                f"r_c = {self.radius}"
            )

    def _gap(self, r: Array) -> tuple[Array, Array]:
        """(s, active): s = 1/(r − r_c) − 1/(R − r_c) where r_c < r < R, else 0."""
        r = np.asarray(r, dtype=float)
        active = (r > self.radius) & (r < self.range)
        x = np.where(active, r - self.radius, 1.0)
        s = np.where(active, 1.0 / x - 1.0 / (self.range - self.radius), 0.0)
        return s, active

    def potential(self, r: Array) -> Array:
        """Φ(r); +inf at or inside the collision radius."""
        s, _ = self._gap(r)
        phi = 0.5 * self.gain * s * s
        return np.where(np.asarray(r) <= self.radius, np.inf, phi)

    def derivative(self, r: Array) -> Array:
        """Φ'(r) = −k s / (r − r_c)² (≤ 0) inside the range, 0 beyond it."""
        s, active = self._gap(r)
        x = np.where(active, np.asarray(r, dtype=float) - self.radius, 1.0)
        return np.where(active, -self.gain * s / (x * x), 0.0)

    def stiffness(self, r: Array) -> Array:
        """κ = Φ''(r) = k (1/(r − r_c)⁴ + 2 s/(r − r_c)³) inside the range, 0 beyond it."""
        s, active = self._gap(r)
        x = np.where(active, np.asarray(r, dtype=float) - self.radius, 1.0)
        return np.where(active, self.gain * (1.0 / x**4 + 2.0 * s / x**3), 0.0)

    def pair_force(self, rel: Array, rel_vel: Array) -> Array:
        """Force on agent i from its neighbour j: ``rel`` = q_i − q_j, ``rel_vel`` = q̇_i − q̇_j,
        shapes ``(..., d)``. −Φ'(r) n − b min(ṙ, 0) n, zero beyond the range."""
        rel = np.asarray(rel, dtype=float)
        r = np.sqrt(np.sum(rel * rel, axis=-1, keepdims=True))
        active = r < self.range
        n = np.divide(rel, r, out=np.zeros_like(rel), where=r > 0)
        rdot = np.sum(n * np.asarray(rel_vel, dtype=float), axis=-1, keepdims=True)
        push = -self.derivative(r) - self.damping * np.minimum(rdot, 0.0)
        return np.where(active, push * n, 0.0)

    def energy(self, q: Array) -> Array:
        """Σ over unordered pairs of Φ(|q_i − q_j|), for positions ``(..., N, d)``."""
        q = np.asarray(q, dtype=float)
        i, j = np.triu_indices(q.shape[-2], k=1)
        r = np.linalg.norm(q[..., i, :] - q[..., j, :], axis=-1)
        return np.sum(self.potential(r), axis=-1)

    def forces(self, q: Array, qdot: Array) -> Array:
        """Every agent's barrier force from all others (centralised; ``(..., N, d)``)."""
        q, qdot = np.asarray(q, dtype=float), np.asarray(qdot, dtype=float)
        rel = q[..., :, None, :] - q[..., None, :, :]
        rel_vel = qdot[..., :, None, :] - qdot[..., None, :, :]
        f = self.pair_force(rel, rel_vel)
        n = q.shape[-2]
        f[..., np.arange(n), np.arange(n), :] = 0.0
        return f.sum(axis=-2)

    def min_distance(self, energy: float) -> float:
        """r_min(V) = r_c + 1/(√(2V/k) + 1/(R − r_c)): the closest two agents can come while
        V = H^cl + ΣΦ ≤ ``energy`` (Φ ≤ V for every pair)."""
        v = float(energy)
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"energy must be finite and ≥ 0, got {energy!r}")
        return self.radius + 1.0 / (
            math.sqrt(2.0 * v / self.gain) + 1.0 / (self.range - self.radius)
        )

"""A collision barrier energy between pairs of agents (docs/theory.md §11).

For a pair at distance r = |q_i − q_j|, with collision radius r_c and range R > r_c,

    Φ(r) = (k/2) (1/(r − r_c) − 1/(R − r_c))²   for r_c < r < R,      Φ(r) = 0 for r ≥ R,

C¹ at R and unbounded as r → r_c. Its force on agent i is −∂Φ/∂q_i = −Φ'(r) n_ij with
n_ij = (q_i − q_j)/r (repulsive: Φ' ≤ 0); agent j gets the opposite. Damping along the line of
approach, −b min(ṙ, 0) n_ij with ṙ = n_ijᵀ(q̇_i − q̇_j), only dissipates. Added to the closed
loop, V = H^cl + Σ_pairs Φ is non-increasing in continuous time, so every pair keeps
r(t) ≥ r_min(V(0)) (:meth:`Barrier.min_distance`).

Decentralised, agent i computes its barrier force from its own observation: the neighbour
slots of an env built with ``neighbours=k`` (:meth:`Barrier.observed_force`), which equals the
all-pairs force while every agent within R is among i's k nearest and the sensing radius ρ ≥ R.
An actuator budget serves the barrier first (:func:`serve_first`).

Functions are batched over leading axes; relative vectors are ``(..., d)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from formation_envs.observation import ObservationLayout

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

    def observed_force(self, layout: ObservationLayout, obs: Array) -> Array:
        """Agent i's barrier force from its observation ``(..., size)`` → ``(..., d)``: the sum
        over its neighbour slots (r = q_j − q_i, w = q̇_j − q̇_i) of :meth:`pair_force`."""
        _require_slots(layout)
        f = layout.unpack_neighbours(np.asarray(obs, dtype=float))
        push = self.pair_force(-f["r"], -f["w"]) * f["mask"]
        return push.sum(axis=-2)

    def check_sensing(self, layout: ObservationLayout, sensing_radius: float) -> None:
        """ValueError unless an env of ``layout`` and ``sensing_radius`` senses every agent
        within R: neighbour slots, and ρ ≥ R."""
        _require_slots(layout)
        if sensing_radius < self.range:
            raise ValueError(
                f"sensing_radius {sensing_radius:g} m is below the barrier range R = "
                f"{self.range:g} m: agents inside R would go unsensed (build the env with "
                f"sensing_radius ≥ {self.range:g})"
            )

    def max_stable_dt(
        self, r: float, mass: float = 1.0, velocity_damping: float = 1.0, closing: bool = False
    ) -> float:
        """The largest stable hold dt of one pair at distance r (docs/theory.md §11): the held
        barrier is a spring κ(r) on the pair's relative coordinate, damped by D^t (each agent's
        velocity term) and, while ``closing``, by the approach damping b. With K = 2κ/m and
        C = (2b + D^t)/m the sampled loop is stable iff dt < min(2C/K, 2/C)."""
        c = (2.0 * self.damping * closing + velocity_damping) / mass
        kappa = float(self.stiffness(r))
        k = 2.0 * kappa / mass
        return min(2.0 * c / k if k > 0 else math.inf, 2.0 / c if c > 0 else math.inf)

    def sampled_radius(
        self, dt: float, mass: float = 1.0, velocity_damping: float = 1.0, closing: bool = False
    ) -> float:
        """r_s: below this distance the held barrier of a pair is unstable at ``dt``
        (:meth:`max_stable_dt` < dt; κ decreases with r on (r_c, R)); r_c if it never is."""
        lo, hi = self.radius, self.range
        if self.max_stable_dt(lo + 1e-12 * (hi - lo), mass, velocity_damping, closing) >= dt:
            return lo
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            if self.max_stable_dt(mid, mass, velocity_damping, closing) >= dt:
                hi = mid
            else:
                lo = mid
        return hi

    def min_distance(self, energy: float) -> float:
        """r_min(V) = r_c + 1/(√(2V/k) + 1/(R − r_c)): the closest two agents can come while
        V = H^cl + ΣΦ ≤ ``energy`` (Φ ≤ V for every pair)."""
        v = float(energy)
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"energy must be finite and ≥ 0, got {energy!r}")
        return self.radius + 1.0 / (
            math.sqrt(2.0 * v / self.gain) + 1.0 / (self.range - self.radius)
        )


def _require_slots(layout: ObservationLayout) -> None:
    if not layout.neighbours:
        raise ValueError(
            "the barrier senses other agents through the observation's neighbour slots: build "
            "the env with neighbours=k (k ≥ 1, e.g. 'all'; formation_envs.config)"
        )


def serve_first(
    priority: Array, rest: Array, bound: float, limit: float | None = None, kind: str = "norm"
) -> Array:
    """u = c·p + s·x for forces ``(..., d)``: the priority force p scaled by the largest
    c ∈ [0, 1] that fits the budget, then the rest x by the largest s ∈ [0, 1] that keeps the sum
    in it. The budget is the box |u_c| ≤ ``bound`` and, when ``limit`` is given, the actuator's
    |u| ≤ L (``kind="norm"``) or |u_c| ≤ L (``"box"``)."""
    with np.errstate(over="ignore"):  # a ratio to a tiny force is +inf: no limit, as meant
        return _serve_first(
            np.asarray(priority, float), np.asarray(rest, float), bound, limit, kind
        )


def _serve_first(p: Array, x: Array, bound: float, limit: float | None, kind: str) -> Array:
    box = bound if limit is None or kind != "box" else min(bound, limit)
    big = np.max(np.abs(p), axis=-1, keepdims=True)
    c = np.minimum(1.0, np.divide(box, big, out=np.ones_like(big), where=big > 0))
    if limit is not None and kind == "norm":
        norm = np.sqrt(np.sum(p * p, axis=-1, keepdims=True))
        c = np.minimum(c, np.divide(limit, norm, out=np.ones_like(norm), where=norm > 0))
    p = c * p
    # the box: s |x_c| ≤ box − sign(x_c) p_c per component (≥ 0, as |p_c| ≤ box)
    room = box - np.sign(x) * p
    ax = np.abs(x)
    per = np.divide(room, ax, out=np.full_like(ax, np.inf), where=ax > 0)
    s = np.minimum(1.0, np.min(per, axis=-1, keepdims=True))
    if limit is not None and kind == "norm":  # |p + s x|² ≤ L²: the larger root of the quadratic
        a = np.sum(x * x, axis=-1, keepdims=True)
        b = np.sum(p * x, axis=-1, keepdims=True)
        cc = np.minimum(np.sum(p * p, axis=-1, keepdims=True) - limit * limit, 0.0)
        root = np.divide(
            -b + np.sqrt(np.maximum(b * b - a * cc, 0.0)),
            a,
            out=np.full_like(a, np.inf),
            where=a > 0,
        )
        s = np.minimum(s, root)
    return p + np.maximum(s, 0.0) * x

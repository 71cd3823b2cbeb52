"""Signed-area constraints (docs/theory.md §6, 2-D): the oriented area of triangle (i, j, k).

A = ½ (q_j − q_i) × (q_k − q_i), a × b = a_x b_y − a_y b_x (counter-clockwise positive).
Error e = A − A*, energy ½e², Jacobian rows ∂A/∂q_i = ½ R(q_j − q_k), ∂A/∂q_j = ½ R(q_k − q_i),
∂A/∂q_k = ½ R(q_i − q_j) with R(x, y) = (y, −x) the rotation by −90°; they sum to zero
(translation invariance). Invariant to translations and rotations, not to scaling or
reflections: added to a distance formation it removes the folded realisations (Anderson et al.,
"Formation shape control with distance and area constraints", IFAC J. Systems and Control,
2017).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np

from formation_envs.constraints import compiled as vec
from formation_envs.constraints.base import ConstraintGroup, ConstraintSpec
from formation_envs.constraints.kernels import (
    as_scalar,
    einsum,
    format_numbers,
    gather,
    scatter_add,
)
from formation_envs.jit import njit

Array = np.ndarray


def cross(a: Array, b: Array) -> Array:
    """a × b = a_x b_y − a_y b_x over the last axis (2-D)."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def rot(x: Array) -> Array:
    """R x = (x_y, −x_x): the rotation by −90° (last axis, 2-D)."""
    return np.stack([x[..., 1], -x[..., 0]], axis=-1)


@dataclass(frozen=True)
class SignedAreaGroup(ConstraintGroup):
    """All signed-area constraints as arrays; ``target`` holds A* (M,)."""

    i: Array
    j: Array
    k: Array
    target: Array

    @classmethod
    def from_specs(cls, specs: Sequence[ConstraintSpec]) -> SignedAreaGroup:
        return cls(
            i=np.array([c.i for c in specs], dtype=np.intp),
            j=np.array([c.j for c in specs], dtype=np.intp),
            k=np.array([c.k for c in specs], dtype=np.intp),
            target=np.array([c.target for c in specs], dtype=float),
        )

    @property
    def size(self) -> int:
        return int(self.i.shape[0])

    def _corners(self, q: Array) -> tuple[Array, Array, Array]:
        return gather(q, self.i), gather(q, self.j), gather(q, self.k)

    def area(self, q: Array) -> Array:
        """A = ½ (q_j − q_i) × (q_k − q_i), shape (B, M)."""
        qi, qj, qk = self._corners(q)
        return 0.5 * cross(qj - qi, qk - qi)

    def error(self, q: Array) -> Array:
        """e = A − A*, shape (B, M)."""
        return self.area(q) - self.target

    def _rows(self, q: Array) -> tuple[Array, Array, Array]:
        """∂A/∂q_i, ∂A/∂q_j, ∂A/∂q_k, each (B, M, 2)."""
        qi, qj, qk = self._corners(q)
        return 0.5 * rot(qj - qk), 0.5 * rot(qk - qi), 0.5 * rot(qi - qj)

    def jacobian_velocity(self, q: Array, qdot: Array) -> Array:
        """J q̇ = Σ_m (∂A/∂q_m)ᵀ q̇_m, shape (B, M)."""
        gi, gj, gk = self._rows(q)
        vi, vj, vk = self._corners(qdot)
        return (
            einsum("bmi,bmi->bm", gi, vi)
            + einsum("bmi,bmi->bm", gj, vj)
            + einsum("bmi,bmi->bm", gk, vk)
        )

    def jacobian_transpose(self, q: Array, w: Array, n_agents: int) -> Array:
        """Jᵀ w scattered to agents (B, N, 2)."""
        gi, gj, gk = self._rows(q)
        w = w[..., None]
        return scatter_add(
            np.concatenate([gi * w, gj * w, gk * w], axis=1),
            np.concatenate([self.i, self.j, self.k]),
            n_agents,
        )

    def true_jacobian(self, q: Array, n_agents: int) -> Array:
        """∂e/∂q (= J) as a dense matrix (B, M, N·2)."""
        gi, gj, gk = self._rows(q)
        bsz, m, d = gi.shape
        jac = np.zeros((bsz, m, n_agents, d))
        idx = np.arange(m)
        jac[:, idx, self.i, :] += gi  # adjacent fancy indices keep (B, M, d)
        jac[:, idx, self.j, :] += gj
        jac[:, idx, self.k, :] += gk
        return jac.reshape(bsz, m, n_agents * d)


@njit(inline="always")
def error(r1, r2, target, vertex, d):
    """e = ½ r1 × r2 − A*: the others are the next two members in cyclic order, so every
    member sees the same oriented area (``target``: (A*, 0))."""
    return (0.5 * (r1[0] * r2[1] - r1[1] * r2[0]) - target[0], 0.0, 0.0)


@njit(inline="always")
def force(e, r1, w1, r2, w2, vertex, damping, d):
    """−½R(r1 − r2)(e + D^s ė), ė = ½(R r2)ᵀw1 − ½(R r1)ᵀw2 (docs/theory.md §6): the
    agent's row of −Jᵀ(e + D^s J q̇), with R the rotation by −90°."""
    p = (r1[1], -r1[0], 0.0)  # R r1
    q = (r2[1], -r2[0], 0.0)  # R r2
    tau = e[0] + damping * (0.5 * (vec.dot(q, w1, 2) - vec.dot(p, w2, 2)))
    return ((-0.5 * (p[0] - q[0])) * tau, (-0.5 * (p[1] - q[1])) * tau, 0.0)


@dataclass(frozen=True)
class SignedArea(ConstraintSpec):
    """Signed-area constraint: ½ (q_j − q_i) × (q_k − q_i) → target (counter-clockwise > 0)."""

    i: int
    j: int
    k: int
    target: float | None = None
    kind: ClassVar[str] = "signed_area"
    member_fields: ClassVar[tuple[str, ...]] = ("i", "j", "k")
    rotation_invariant: ClassVar[bool] = True
    scaling_invariant: ClassVar[bool] = False
    length_power: ClassVar[int] = 2
    symbol: ClassVar[str] = "A"
    damping_gain: ClassVar[str] = "D_s"
    damping_default: ClassVar[float] = 1.0
    damping_doc: ClassVar[str] = "signed-area damping D^s (docs/theory.md §6; not in the paper)"
    dims: ClassVar[tuple[int, ...]] = (2,)
    group_type: ClassVar[type] = SignedAreaGroup
    error_kernel: ClassVar[Callable] = error
    force_kernel: ClassVar[Callable] = force

    @property
    def legs(self) -> tuple[tuple[int, int], ...]:
        return ((self.i, self.j), (self.i, self.k), (self.j, self.k))

    def describe(self) -> str:
        return f"SignedArea({self.i}, {self.j}, {self.k}, target={format_numbers(self.target)})"

    def check_target(self, dim: int) -> None:
        t = as_scalar(self.target)
        if t is None or not np.isfinite(t):
            raise ValueError(f"{self.describe()}: signed-area target must be a finite number")

    def with_target_from(self, positions: Array) -> SignedArea:
        qi, qj, qk = (np.asarray(positions[m], dtype=float) for m in self.members)
        return replace(self, target=float(0.5 * cross(qj - qi, qk - qi)))

    def observed_by(self, agent: int, dim: int) -> tuple[int, int, Array, bool]:
        """The other two members in cyclic order after ``agent`` (i → (j, k), j → (k, i),
        k → (i, j)), so that ½ r1 × r2 = A from every member."""
        m = self.members
        p = m.index(agent)
        target = np.zeros(dim)
        target[0] = self.target
        return m[(p + 1) % 3], m[(p + 2) % 3], target, False

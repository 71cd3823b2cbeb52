"""Angle constraints (docs/theory.md §2, 2-D): the angle θ_l at ``vertex`` a between b and c.

With s_ab = unit(q_b − q_a), s_ac = unit(q_c − q_a): error e_l = cos θ_l − cos θ*_l,
cos θ_l = s_abᵀ s_ac, energy ½e², R^a q̇ = g_bᵀ(q̇_b − q̇_a) + g_cᵀ(q̇_c − q̇_a) with
g_b = P_{s_ab} s_ac/|q_b − q_a|, g_c = P_{s_ac} s_ab/|q_c − q_a|. Invariant to translations,
rotations and uniform scaling.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np

from formation_envs.constraints import compiled as vec
from formation_envs.constraints.base import ConstraintGroup, ConstraintSpec
from formation_envs.constraints.kernels import (
    TINY,
    as_scalar,
    einsum,
    format_numbers,
    gather,
    norm,
    project,
    scatter_add,
)
from formation_envs.jit import njit

Array = np.ndarray


@dataclass(frozen=True)
class AngleGroup(ConstraintGroup):
    """All angle constraints as arrays; ``target`` holds cos θ* (M,)."""

    vertex: Array
    b: Array
    c: Array
    target: Array

    @classmethod
    def from_specs(cls, specs: Sequence[ConstraintSpec]) -> AngleGroup:
        return cls(
            vertex=np.array([c.vertex for c in specs], dtype=np.intp),
            b=np.array([c.b for c in specs], dtype=np.intp),
            c=np.array([c.c for c in specs], dtype=np.intp),
            target=np.cos(np.array([c.target for c in specs], dtype=float)),
        )

    @property
    def size(self) -> int:
        return int(self.vertex.shape[0])

    def _geometry(self, q: Array) -> tuple[Array, Array, Array, Array, Array, Array]:
        """s_ab, s_ac, |q_b − q_a|, |q_c − q_a|, g_b, g_c."""
        qa = gather(q, self.vertex)
        zab = gather(q, self.b) - qa
        zac = gather(q, self.c) - qa
        rab = np.maximum(norm(zab), TINY)
        rac = np.maximum(norm(zac), TINY)
        sab = zab / rab[..., None]
        sac = zac / rac[..., None]
        gb = project(sab, sac) / rab[..., None]
        gc = project(sac, sab) / rac[..., None]
        return sab, sac, rab, rac, gb, gc

    def cosine(self, q: Array) -> Array:
        """cos θ_l = s_abᵀ s_ac, shape (B, M)."""
        sab, sac, *_ = self._geometry(q)
        return einsum("bmi,bmi->bm", sab, sac)

    def error(self, q: Array) -> Array:
        """e_l = cos θ_l − cos θ_l*, shape (B, M)."""
        return self.cosine(q) - self.target

    def jacobian_velocity(self, q: Array, qdot: Array) -> Array:
        """R^a q̇ = g_b·(q̇_b − q̇_a) + g_c·(q̇_c − q̇_a), shape (B, M)."""
        *_, gb, gc = self._geometry(q)
        va = gather(qdot, self.vertex)
        return einsum("bmi,bmi->bm", gb, gather(qdot, self.b) - va) + einsum(
            "bmi,bmi->bm", gc, gather(qdot, self.c) - va
        )

    def jacobian_transpose(self, q: Array, w: Array, n_agents: int) -> Array:
        """(R^a)ᵀ w scattered to agents (B, N, d)."""
        *_, gb, gc = self._geometry(q)
        fb = gb * w[..., None]
        fc = gc * w[..., None]
        return scatter_add(
            np.concatenate([-(fb + fc), fb, fc], axis=1),
            np.concatenate([self.vertex, self.b, self.c]),
            n_agents,
        )

    def true_jacobian(self, q: Array, n_agents: int) -> Array:
        """∂e/∂q = R^a as a dense matrix (B, M, N·d)."""
        *_, gb, gc = self._geometry(q)
        bsz, m, d = gb.shape
        jac = np.zeros((bsz, m, n_agents, d))
        idx = np.arange(m)
        jac[:, idx, self.vertex, :] -= gb + gc  # adjacent fancy indices keep (B, M, d)
        jac[:, idx, self.b, :] += gb
        jac[:, idx, self.c, :] += gc
        return jac.reshape(bsz, m, n_agents * d)


@njit(inline="always")
def _legs(r1, r2, vertex):
    """The vectors from the vertex to this member's end (u) and to the third member (v): at the
    vertex (r1, r2); elsewhere the vertex sits at r1, so (−r1, r2 − r1)."""
    if vertex:
        return r1, r2
    return vec.neg(r1), vec.sub(r2, r1)


@njit(inline="always")
def error(r1, r2, target, vertex, d):
    """e = cos θ − cos θ* seen from a member, cos θ = cos ∠(u, v) (``target``: (cos θ*, 0))."""
    u, v = _legs(r1, r2, vertex)
    cos = vec.dot(vec.divide(u, vec.norm_floor(u, 2)), vec.divide(v, vec.norm_floor(v, 2)), 2)
    return (cos - target[0], 0.0, 0.0)


@njit(inline="always")
def force(e, r1, w1, r2, w2, vertex, damping, d):
    """∓g (e + d^a ė), paper eq. (cla) with the erratum's minus sign: (g_u + g_v)τ at the
    vertex, −g_u τ at the other members, g_u = P_{s_u} s_v/|u|, ė = g_uᵀu̇ + g_vᵀv̇."""
    u, v = _legs(r1, r2, vertex)
    du, dv = _legs(w1, w2, vertex)
    nu, nv = vec.norm_floor(u, 2), vec.norm_floor(v, 2)
    su, sv = vec.divide(u, nu), vec.divide(v, nv)
    gu = vec.divide(vec.project(su, sv, 2), nu)
    gv = vec.divide(vec.project(sv, su, 2), nv)
    tau = e[0] + damping * (vec.dot(gu, du, 2) + vec.dot(gv, dv, 2))
    if vertex:
        return vec.scale((gu[0] + gv[0], gu[1] + gv[1], 0.0), tau)
    return vec.scale(vec.neg(gu), tau)


@dataclass(frozen=True)
class Angle(ConstraintSpec):
    """Angle constraint: the angle θ at agent ``vertex`` between ``b`` and ``c`` → target (rad)."""

    vertex: int
    b: int
    c: int
    target: float | None = None
    kind: ClassVar[str] = "angle"
    member_fields: ClassVar[tuple[str, ...]] = ("vertex", "b", "c")
    rotation_invariant: ClassVar[bool] = True
    scaling_invariant: ClassVar[bool] = True
    symbol: ClassVar[str] = r"\theta"
    damping_gain: ClassVar[str] = "d_a"
    damping_default: ClassVar[float] = 3.0
    damping_doc: ClassVar[str] = "angle damping d^a_l of eq. (dca)/(cla) (paper: 3)"
    dims: ClassVar[tuple[int, ...]] = (2,)
    group_type: ClassVar[type] = AngleGroup
    error_kernel: ClassVar[Callable] = error
    force_kernel: ClassVar[Callable] = force

    @property
    def legs(self) -> tuple[tuple[int, int], ...]:
        return ((self.vertex, self.b), (self.vertex, self.c))

    def key(self) -> tuple:
        return (self.kind, self.vertex, frozenset((self.b, self.c)))

    def describe_target(self) -> str:
        t = as_scalar(self.target)
        if t is not None:
            return f"{np.degrees(t):.4g}°"
        return "?" if self.target is None else format_numbers(self.target)

    def describe(self) -> str:
        return (
            f"Angle(vertex={self.vertex}, b={self.b}, c={self.c}, target={self.describe_target()})"
        )

    def check_target(self, dim: int) -> None:
        t = as_scalar(self.target)
        if t is None or not (np.isfinite(t) and 0.0 < t < np.pi):
            raise ValueError(f"{self.describe()}: angle target must lie in (0, π) radians")

    def with_target_from(self, positions: Array) -> Angle:
        u = positions[self.b] - positions[self.vertex]
        v = positions[self.c] - positions[self.vertex]
        self.check_nonzero(u, v)
        cos = float(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)))
        return replace(self, target=float(np.arccos(np.clip(cos, -1.0, 1.0))))

    def observed_by(self, agent: int, dim: int) -> tuple[int, int, Array, bool]:
        """At the vertex the others are (b, c); elsewhere (vertex, the remaining member)."""
        a, b, c = self.members
        if agent == a:
            others = (b, c)
        else:
            others = (a, c if agent == b else b)
        target = np.zeros(dim)
        target[0] = np.cos(self.target)
        return *others, target, agent == a

"""Bearing constraints (docs/theory.md §2): s_j = z_j/|z_j| → s*_j (a unit vector).

Error e = s − s*, energy ½|e|², J q̇ = P_s ż/|z| with P_s = I − s sᵀ. Invariant to translations
and uniform scaling.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np

from formation_envs.constraints import compiled as vec
from formation_envs.constraints.base import EdgeGroup, EdgeSpec
from formation_envs.constraints.displacement import _numeric
from formation_envs.constraints.kernels import TINY, norm, project
from formation_envs.jit import njit

Array = np.ndarray


class BearingGroup(EdgeGroup):
    """Bearing kernels: e = s − s* (B, E, d)."""

    def error_from(self, z: Array, z2: Array | None = None) -> Array:
        return z / np.maximum(norm(z) if z2 is None else np.sqrt(z2), TINY)[..., None] - self.target

    def edge_jacobian_velocity(self, z: Array, zdot: Array) -> Array:
        r = np.maximum(norm(z), TINY)
        return project(z / r[..., None], zdot) / r[..., None]

    def edge_force(self, z: Array, w: Array) -> Array:
        r = np.maximum(norm(z), TINY)
        return project(z / r[..., None], w) / r[..., None]

    def edge_block(self, z: Array) -> Array:
        d = z.shape[-1]
        r = np.maximum(norm(z), TINY)
        s = z / r[..., None]
        return (np.eye(d) - s[..., :, None] * s[..., None, :]) / r[..., None, None]


@njit(inline="always")
def error(r1, r2, target, vertex, d):
    """e = unit(r1) − s*."""
    return vec.sub(vec.divide(r1, vec.norm_floor(r1, d)), target)


@njit(inline="always")
def force(e, r1, w1, r2, w2, vertex, damping, d):
    """P_r/|r| (e + D^b P_r w/|r|), paper eq. (clb)."""
    n1 = vec.norm_floor(r1, d)
    s = vec.divide(r1, n1)
    pw = vec.scale(vec.project(s, w1, d), damping)
    g = (e[0] + pw[0] / n1, e[1] + pw[1] / n1, e[2] + pw[2] / n1)
    return vec.divide(vec.project(s, g, d), n1)


@dataclass(frozen=True)
class Bearing(EdgeSpec):
    """Bearing constraint ``s_j = unit(q_head − q_tail) → target`` (a unit vector in R^d)."""

    tail: int
    head: int
    target: tuple[float, ...] | None = None
    kind: ClassVar[str] = "bearing"
    rotation_invariant: ClassVar[bool] = False
    scaling_invariant: ClassVar[bool] = True
    vector_error: ClassVar[bool] = True
    symbol: ClassVar[str] = "s"
    damping_gain: ClassVar[str] = "D_b"
    damping_default: ClassVar[float] = 1.0
    damping_doc: ClassVar[str] = (
        "bearing damping D^b_j = D_b · I_d of eq. (dcb)/(clb) (paper: diag(1, 1))"
    )
    group_type: ClassVar[type] = BearingGroup
    error_kernel: ClassVar[Callable] = error
    force_kernel: ClassVar[Callable] = force

    def check_target(self, dim: int) -> None:
        tgt = np.asarray(self.target, dtype=float) if _numeric(self.target) else None
        if tgt is None or tgt.shape != (dim,) or not np.all(np.isfinite(tgt)):
            raise ValueError(
                f"{self.describe()}: target must be {dim} finite numbers, got {self.target!r}"
            )
        if abs(np.linalg.norm(tgt) - 1.0) > 1e-6:
            raise ValueError(
                f"{self.describe()}: bearing target must be a unit vector "
                f"(norm {np.linalg.norm(tgt):.6g})"
            )

    def with_target_from(self, positions: Array) -> Bearing:
        z = positions[self.head] - positions[self.tail]
        self.check_nonzero(z)
        r = float(np.linalg.norm(z))
        return replace(self, target=tuple(float(x) for x in z / r))

"""Displacement constraints (docs/theory.md §2): z_j = q_head − q_tail → z*_j ∈ R^d.

Error e = z − z*, energy ½|e|², J = the incidence map (J q̇ = ż). Invariant to translations only.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np

from formation_envs.constraints import compiled as vec
from formation_envs.constraints.base import EdgeGroup, EdgeSpec
from formation_envs.jit import njit

Array = np.ndarray


class DisplacementGroup(EdgeGroup):
    """Displacement kernels: e = z − z* (B, E, d)."""

    def error_from(self, z: Array, z2: Array | None = None) -> Array:
        return z - self.target

    def edge_jacobian_velocity(self, z: Array, zdot: Array) -> Array:
        return zdot

    def edge_force(self, z: Array, w: Array) -> Array:
        return w

    def edge_block(self, z: Array) -> Array:
        bsz, e_count, d = z.shape
        return np.broadcast_to(np.eye(d), (bsz, e_count, d, d))


@njit(inline="always")
def error(r1, r2, target, vertex, d):
    """e = r1 − z*: the measured minus the desired q_j − q_i."""
    return vec.sub(r1, target)


@njit(inline="always")
def force(e, r1, w1, r2, w2, vertex, damping, d):
    """(r − r*) + D^f w, paper eqs. (uy), (uc)."""
    return (e[0] + damping * w1[0], e[1] + damping * w1[1], e[2] + damping * w1[2])


@dataclass(frozen=True)
class Displacement(EdgeSpec):
    """Relative-position constraint ``z_j = q_head − q_tail → target`` (a vector in R^d)."""

    tail: int
    head: int
    target: tuple[float, ...] | None = None
    kind: ClassVar[str] = "displacement"
    rotation_invariant: ClassVar[bool] = False
    scaling_invariant: ClassVar[bool] = False
    length_power: ClassVar[int] = 1
    vector_error: ClassVar[bool] = True
    symbol: ClassVar[str] = "z"
    damping_gain: ClassVar[str] = "D_f"
    damping_default: ClassVar[float] = 1.0
    damping_doc: ClassVar[str] = (
        "displacement damping D^f_j = D_f · I_d of eq. (vc) (paper: diag(1, 1))"
    )
    group_type: ClassVar[type] = DisplacementGroup
    error_kernel: ClassVar[Callable] = error
    force_kernel: ClassVar[Callable] = force

    def check_target(self, dim: int) -> None:
        tgt = np.asarray(self.target, dtype=float) if _numeric(self.target) else None
        if tgt is None or tgt.shape != (dim,) or not np.all(np.isfinite(tgt)):
            raise ValueError(
                f"{self.describe()}: target must be {dim} finite numbers, got {self.target!r}"
            )

    def with_target_from(self, positions: Array) -> Displacement:
        z = positions[self.head] - positions[self.tail]
        return replace(self, target=tuple(float(x) for x in z))

    def length(self) -> float | None:
        return float(np.linalg.norm(self.target))


def _numeric(value: object) -> bool:
    """Whether ``value`` converts to a float array."""
    try:
        np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return False
    return True

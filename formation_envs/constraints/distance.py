"""Distance constraints (docs/theory.md §2): |z_j| → d*_j, z_j = q_head − q_tail.

Error e = |z|² − d*², energy ¼e², control Jacobian R^d q̇ = zᵀż (the true ∂e/∂q is 2R^d).
Invariant to translations and rotations.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np

from formation_envs.constraints import compiled as vec
from formation_envs.constraints.base import EdgeGroup, EdgeSpec
from formation_envs.constraints.kernels import einsum
from formation_envs.jit import njit

Array = np.ndarray


class DistanceGroup(EdgeGroup):
    """Distance kernels: e = |z|² − d*² (B, E)."""

    def error_from(self, z: Array, z2: Array | None = None) -> Array:
        return (einsum("bei,bei->be", z, z) if z2 is None else z2) - self._target_sq

    def edge_jacobian_velocity(self, z: Array, zdot: Array) -> Array:
        return einsum("bei,bei->be", z, zdot)

    def edge_force(self, z: Array, w: Array) -> Array:
        return z * w[..., None]

    def edge_block(self, z: Array) -> Array:
        return 2.0 * z[:, :, None, :]


@njit(inline="always")
def error(r1, r2, target, vertex, d):
    """e = |r1|² − d*² (the target field is (d*, 0, …), the error field (e, 0, …))."""
    return (vec.dot(r1, r1, d) - target[0] * target[0], 0.0, 0.0)


@njit(inline="always")
def force(e, r1, w1, r2, w2, vertex, damping, d):
    """r (e + D^d rᵀw), paper eq. (cld)."""
    return vec.scale(r1, e[0] + damping * vec.dot(r1, w1, d))


@dataclass(frozen=True)
class Distance(EdgeSpec):
    """Distance constraint ``|q_head − q_tail| → target`` (the distance d*, not its square)."""

    tail: int
    head: int
    target: float | None = None
    kind: ClassVar[str] = "distance"
    rotation_invariant: ClassVar[bool] = True
    scaling_invariant: ClassVar[bool] = False
    length_power: ClassVar[int] = 2
    energy_weight: ClassVar[float] = 0.25
    symbol: ClassVar[str] = "d"
    damping_gain: ClassVar[str] = "D_d"
    damping_default: ClassVar[float] = 1.0
    damping_doc: ClassVar[str] = "distance damping D^d_j of eq. (dcd)/(cld) (paper: 1)"
    head_sign: ClassVar[float] = 1.0  # |z|² is the same from both ends
    group_type: ClassVar[type] = DistanceGroup
    error_kernel: ClassVar[Callable] = error
    force_kernel: ClassVar[Callable] = force

    def check_target(self, dim: int) -> None:
        try:
            tgt = np.asarray(self.target, dtype=float)
        except (TypeError, ValueError):
            tgt = None
        if tgt is None or tgt.shape != () or not np.isfinite(tgt) or tgt <= 0:
            raise ValueError(f"{self.describe()}: distance target must be finite and > 0")

    def with_target_from(self, positions: Array) -> Distance:
        z = positions[self.head] - positions[self.tail]
        self.check_nonzero(z)
        return replace(self, target=float(np.linalg.norm(z)))

    def length(self) -> float | None:
        return float(np.linalg.norm(self.target))

    def slot_target(self, sign: float, dim: int) -> Array:
        target = np.zeros(dim)
        target[0] = self.target
        return target

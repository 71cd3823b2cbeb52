"""Distance constraints (docs/theory.md §2): |z_j| → d*_j, z_j = q_head − q_tail.

Error e = |z|² − d*², energy ¼e², control Jacobian R^d q̇ = zᵀż (the true ∂e/∂q is 2R^d).
Invariant to translations and rotations.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np

from formation_envs.constraints.base import EdgeGroup, EdgeSpec
from formation_envs.constraints.kernels import einsum, slot_dot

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

    @staticmethod
    def passivity_force(f: dict[str, Array], damping: float) -> Array:
        """The passivity law's force on the observing agent per slot (``f``: the slot fields of
        ``ObservationLayout.unpack``): r (e + D^d rᵀw), paper eq. (cld)."""
        r1 = f["r1"]
        return r1 * (f["error"][..., :1] + damping * slot_dot(r1, f["w1"]))

    @staticmethod
    def slot_error(target: Array, is_vertex: Array, r1: Array, r2: Array) -> Array:
        """|r1|² − d*² (the field is (e, 0, …); the target field is (d*, 0, …))."""
        return np.sum(r1**2, axis=-1) - target[..., 0] ** 2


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
    head_sign: ClassVar[float] = 1.0  # |z|² is the same from both ends
    group_type: ClassVar[type] = DistanceGroup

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

"""Bearing constraints (docs/theory.md §2): s_j = z_j/|z_j| → s*_j (a unit vector).

Error e = s − s*, energy ½|e|², J q̇ = P_s ż/|z| with P_s = I − s sᵀ. Invariant to translations
and uniform scaling.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np

from formation_envs.constraints.base import EdgeGroup, EdgeSpec
from formation_envs.constraints.displacement import _numeric
from formation_envs.constraints.kernels import (
    TINY,
    norm,
    project,
    slot_project,
    slot_unit_and_norm,
    unit,
)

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

    @staticmethod
    def passivity_force(f: dict[str, Array], damping: float) -> Array:
        """The passivity law's force on the observing agent per slot (``f``: the slot fields of
        ``ObservationLayout.unpack``): P_r/|r| (e + D^b P_r w/|r|), paper eq. (clb)."""
        s1, n1 = slot_unit_and_norm(f["r1"])
        return slot_project(s1, f["error"] + damping * slot_project(s1, f["w1"]) / n1) / n1

    @staticmethod
    def slot_error(target: Array, is_vertex: Array, r1: Array, r2: Array) -> Array:
        """unit(r1) − target."""
        return unit(r1) - target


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
    group_type: ClassVar[type] = BearingGroup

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

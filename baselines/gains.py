"""The passivity controllers' gains (docs/theory.md §4): a leaf module, so that the
controller, its stability bound and its reference closed loop all import it without an import
circle."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from formation_envs.constraints import KINDS, REGISTRY


@dataclass(frozen=True)
class Gains:
    """Controller gains; the defaults are the paper's Section 5 values (docs/theory.md §4).

    Args:
        D_t: velocity damping D^t_i = D_t · I_d of eq. (uv) (paper: diag(1, 1); for examples
            2–5 the paper is silent and D^t = I is used, docs/paper_choices.md).
        D_f: displacement damping D^f_j = D_f · I_d of eq. (vc) (paper: diag(1, 1)).
        D_d: distance damping D^d_j of eq. (dcd)/(cld) (paper: 1).
        D_b: bearing damping D^b_j = D_b · I_d of eq. (dcb)/(clb) (paper: diag(1, 1)).
        d_a: angle damping d^a_l of eq. (dca)/(cla) (paper: 3).
        D_s: signed-area damping D^s (docs/theory.md §6; not in the paper).
        k_f: formation stiffness k_f multiplying the formation term −Jᵀe (1: the paper's law;
            any k_f ≥ 0 keeps the loop passive with the energy ½ξᵀMξ + k_f·V, docs/theory.md
            §3). Tuned values: :meth:`tuned`.
    """

    D_t: float = 1.0
    D_f: float = 1.0
    D_d: float = 1.0
    D_b: float = 1.0
    d_a: float = 3.0
    D_s: float = 1.0
    k_f: float = 1.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, int | float | np.floating | np.integer)) or isinstance(
                value, bool
            ):
                raise ValueError(f"gain {f.name} must be a number, got {value!r}")
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"gain {f.name} must be finite and ≥ 0, got {value!r}")

    def damping(self, kind: str) -> float:
        """The formation damping of a constraint type (:data:`DAMPING_GAIN`: D^f, D^d, …)."""
        if kind not in DAMPING_GAIN:
            raise ValueError(f"unknown constraint type {kind!r}; expected one of {KINDS}")
        return getattr(self, DAMPING_GAIN[kind])

    @classmethod
    def tuned(cls, task: str, conditions: str) -> Gains:
        """The gains tuned for ``task`` under benchmark ``conditions`` (:mod:`baselines.tuned`)."""
        from baselines.tuned import tuned_gains

        return tuned_gains(task, conditions)


#: The :class:`Gains` field holding each constraint type's formation damping D (each type's
#: ``damping_gain``, from the constraint registry).
DAMPING_GAIN: dict[str, str] = {kind: spec.damping_gain for kind, spec in REGISTRY.items()}

"""The passivity controllers' gains (docs/theory.md §4): a leaf module, so that the
controller, its stability bound and its reference closed loop all import it without an import
circle."""

from __future__ import annotations

from dataclasses import field, fields, make_dataclass

import numpy as np

from formation_envs.constraints import KINDS, REGISTRY


class _GainMethods:
    """The methods of :class:`Gains` (whose fields are made from the constraint registry)."""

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


_VELOCITY_DOC = (
    "velocity damping D^t_i = D_t · I_d of eq. (uv) (paper: diag(1, 1); for examples 2–5 the "
    "paper is silent and D^t = I is used, docs/paper_choices.md)"
)
_STIFFNESS_DOC = (
    "formation stiffness k_f multiplying the formation term −Jᵀe (1: the paper's law; any "
    "k_f ≥ 0 keeps the loop passive with the energy ½ξᵀMξ + k_f·V, docs/theory.md §3). "
    "Tuned values: :meth:`tuned`"
)
_GAINS = [
    ("D_t", 1.0, _VELOCITY_DOC),
    *((s.damping_gain, s.damping_default, s.damping_doc) for s in REGISTRY.values()),
    ("k_f", 1.0, _STIFFNESS_DOC),
]

#: Controller gains, all ≥ 0; the defaults are the paper's Section 5 values (docs/theory.md §4):
#: D_t, then each registered constraint type's formation damping (its spec's ``damping_gain``,
#: with its default), then k_f.
Gains = make_dataclass(
    "Gains",
    [(name, float, field(default=default)) for name, default, _ in _GAINS],
    bases=(_GainMethods,),
    frozen=True,
    namespace={"__module__": __name__},
)
Gains.__doc__ = (
    "Controller gains; the defaults are the paper's Section 5 values (docs/theory.md §4).\n\n"
    "    Args:\n" + "".join(f"        {name}: {doc}.\n" for name, _, doc in _GAINS)
)


#: The :class:`Gains` field holding each constraint type's formation damping D (each type's
#: ``damping_gain``, from the constraint registry).
DAMPING_GAIN: dict[str, str] = {kind: spec.damping_gain for kind, spec in REGISTRY.items()}

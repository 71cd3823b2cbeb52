"""Formation constraints (docs/theory.md §2): one module per type behind one registry.

``from formation_envs.constraints import Distance`` etc. Each type module defines the spec (a
frozen dataclass) and its batched kernels (:mod:`formation_envs.constraints.base` describes the
interface). The registration below fixes the canonical order of the types
(``Formation.groups``, the observation one-hot); new types go at the end.

To add a type: write ``formation_envs/constraints/<type>.py`` (a :class:`ConstraintSpec` with
its compiled ``error_kernel`` and ``force_kernel`` (:mod:`~formation_envs.constraints.compiled`)
and its ``baselines.Gains`` damping field, and its :class:`ConstraintGroup` with the numpy
error and Jacobians) and register it below: the step, the conditions, the observations and
the passivity law find it by its registry position.

Example (a unit triangle: distances, and the counter-clockwise signed area ½)::

    >>> import numpy as np
    >>> from formation_envs import Distance, Formation, SignedArea
    >>> q = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    >>> f = Formation.from_shape(q, [Distance(0, 1), Distance(1, 2), SignedArea(0, 1, 2)])
    >>> [round(float(c.target), 3) for c in f.constraints]
    [1.0, 1.414, 0.5]
    >>> bool(f.max_error(q[None])[0] < 1e-12)
    True
"""

from __future__ import annotations

from formation_envs.constraints.angle import Angle, AngleGroup
from formation_envs.constraints.base import (
    REGISTRY,
    ConstraintGroup,
    ConstraintSpec,
    EdgeGroup,
    EdgeSpec,
    Incidence,
    kinds,
    register,
)
from formation_envs.constraints.bearing import Bearing
from formation_envs.constraints.displacement import Displacement
from formation_envs.constraints.distance import Distance
from formation_envs.constraints.kernels import TINY, einsum, gather, row_sum, scatter_add
from formation_envs.constraints.signed_area import SignedArea

for _spec in (Displacement, Distance, Bearing, Angle, SignedArea):  # canonical order; append new
    register(_spec)

#: Any constraint spec (the base class of every registered type).
Constraint = ConstraintSpec
#: Any group of constraints of one type.
Group = ConstraintGroup
#: The registered constraint classes and kinds, in canonical order.
CONSTRAINT_TYPES: tuple[type[ConstraintSpec], ...] = tuple(REGISTRY.values())
KINDS: tuple[str, ...] = kinds()


def members(c: ConstraintSpec) -> tuple[int, ...]:
    """The agents a constraint involves (vertex first for angles)."""
    return c.members


def constraint_type(kind: str) -> type[ConstraintSpec]:
    """The registered spec class of ``kind`` (``ValueError`` naming the known kinds)."""
    if kind not in REGISTRY:
        raise ValueError(f"unknown constraint type {kind!r}; expected one of {KINDS}")
    return REGISTRY[kind]


__all__ = [
    "CONSTRAINT_TYPES",
    "KINDS",
    "REGISTRY",
    "TINY",
    "Angle",
    "AngleGroup",
    "Bearing",
    "Constraint",
    "ConstraintGroup",
    "ConstraintSpec",
    "Displacement",
    "Distance",
    "EdgeGroup",
    "EdgeSpec",
    "Group",
    "SignedArea",
    "Incidence",
    "constraint_type",
    "einsum",
    "gather",
    "members",
    "register",
    "row_sum",
    "scatter_add",
]

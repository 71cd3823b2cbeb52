"""The constraint-type interface and its registry (docs/theory.md §2).

A constraint type is two classes in one module:

* a frozen dataclass subclassing :class:`ConstraintSpec`: one constraint as the user writes it
  (members and target), its validation and description, its ``from_shape`` target, its
  invariances (rigidity counting), its legs (sensing graph, drawing) and what each member
  observes of it (the local-frame target and error of the observation slot);
* a :class:`ConstraintGroup`: every constraint of the type in a formation as index arrays, with
  the batched kernels: error ``e``, the energy term of ``H``, ``J q̇``, ``Jᵀ w`` (so the energy
  gradient is exactly ``Jᵀ e``) and the dense ∂e/∂q.

:func:`register` puts the spec class in :data:`REGISTRY` (done once, in the package's
``__init__``); its registration order is the canonical order of the types
(``Formation.groups``, the observation one-hot). Nothing outside the type modules and that
one registration line lists the types: they are read from the registry.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Any, ClassVar

import numpy as np

from formation_envs.constraints.kernels import (
    TINY,
    einsum,
    format_numbers,
    gather,
    norm,
    row_sum,
    scatter_add,
)

Array = np.ndarray


class ConstraintSpec(ABC):
    """One constraint of a formation (a frozen dataclass in each type's module).

    Class attributes every type sets:
        kind: the registry key (``"distance"`` …).
        member_fields: names of the fields holding agent indices, in :attr:`members` order.
        rotation_invariant, scaling_invariant: whether the error is invariant to rotations /
            uniform scaling of the whole formation (translations always), for rigidity counting.
        energy_weight: w with energy = w |e|² per constraint (the energy term of H).
        vector_error: the error is a d-vector (else a scalar).
        symbol: the constraint's symbol in figure labels (``d`` for d_1 …).
        damping_gain: the ``baselines.Gains`` field of its formation damping (``"D_d"`` …),
            ``damping_default`` its default and ``damping_doc`` its description.
        dims: the dimensions d the type supports.
        error_kernel, force_kernel: the type's compiled error and passivity force term, the
            one home of both formulas (:mod:`formation_envs.constraints.compiled`).
    """

    kind: ClassVar[str]
    member_fields: ClassVar[tuple[str, ...]]
    rotation_invariant: ClassVar[bool]
    scaling_invariant: ClassVar[bool]
    energy_weight: ClassVar[float] = 0.5
    #: the power of length in the error (distance |z|² − d*²: 2); the realiser judges "met" in
    #: the formation's own units with it
    length_power: ClassVar[int] = 0
    vector_error: ClassVar[bool] = False
    symbol: ClassVar[str]
    damping_gain: ClassVar[str]
    damping_default: ClassVar[float] = 1.0
    damping_doc: ClassVar[str] = ""
    dims: ClassVar[tuple[int, ...]] = (2, 3)
    group_type: ClassVar[type[ConstraintGroup]]
    error_kernel: ClassVar[Callable]
    force_kernel: ClassVar[Callable]
    target: Any

    # ------------------------------------------------------------------ structure
    @property
    def members(self) -> tuple[int, ...]:
        """The agents the constraint involves, in ``member_fields`` order."""
        return tuple(getattr(self, f) for f in self.member_fields)

    @property
    def legs(self) -> tuple[tuple[int, int], ...]:
        """The agent pairs the constraint measures (sensing graph, drawing): an edge by default."""
        return (self.members[:2],)

    def relabel(self, new: Mapping[int, int]) -> ConstraintSpec:
        """The same constraint with agent ``i`` renamed ``new[i]``."""
        return replace(self, **{f: new[getattr(self, f)] for f in self.member_fields})

    def key(self) -> tuple:
        """Two constraints with the same key are duplicates (same type and agent set)."""
        return (self.kind, frozenset(self.members))

    # ------------------------------------------------------------------ description, validation
    def describe_target(self) -> str:
        """The target as shown in error messages (never raises, whatever its type)."""
        return format_numbers(self.target)

    def describe(self) -> str:
        """The constraint for error messages, e.g. ``Distance(0→1, target=1.414)``."""
        tail, head = self.members[:2]
        return f"{type(self).__name__}({tail}→{head}, target={self.describe_target()})"

    def validate(self, dim: int) -> None:
        """Raise ``ValueError`` (naming the constraint) if the target is invalid in R^dim."""
        if dim not in self.dims:
            dims = " or ".join(map(str, self.dims))
            raise ValueError(
                f"{self.describe()}: {self.kind} constraints need dim={dims}, got dim={dim}"
            )
        self.check_target(dim)

    @abstractmethod
    def check_target(self, dim: int) -> None:
        """Raise ``ValueError`` if ``target`` is not a valid target of this type in R^dim."""

    @abstractmethod
    def with_target_from(self, positions: Array) -> ConstraintSpec:
        """The constraint with the target read off the shape ``positions`` (N, d)."""

    def check_nonzero(self, *vectors: Array) -> None:
        """Raise ``ValueError`` if a vector of the reference shape vanishes."""
        for v in vectors:
            if np.linalg.norm(v) < 1e-9:
                raise ValueError(f"{self.describe()}: agents coincide in the reference shape")

    def length(self) -> float | None:
        """A length the target fixes (the realiser's scale), or None."""
        return None

    # ------------------------------------------------------------------ observation
    @abstractmethod
    def observed_by(self, agent: int, dim: int) -> tuple[int, int, Array, bool]:
        """What member ``agent`` observes: (other1, other2, target (d,), is_vertex).

        ``other2 == agent`` when there is no second other member (r2 = w2 = 0).
        """


class ConstraintGroup(ABC):
    """All constraints of one type in a formation, as arrays, with the batched kernels.

    Positions ``q`` are ``(B, N, d)``; errors ``(B, M)`` (scalar types) or ``(B, M, d)``.
    """

    spec_type: ClassVar[type[ConstraintSpec]]

    @classmethod
    @abstractmethod
    def from_specs(cls, specs: Sequence[ConstraintSpec]) -> ConstraintGroup:
        """The group of ``specs`` (all of this type, formation order)."""

    @property
    def kind(self) -> str:
        return self.spec_type.kind

    @property
    @abstractmethod
    def size(self) -> int:
        """Number of constraints M."""

    @abstractmethod
    def error(self, q: Array) -> Array:
        """e, (B, M) or (B, M, d)."""

    def energy(self, q: Array) -> Array:
        """The energy term of H per formation (B,): Σ w |e|²."""
        return self.energy_from(self.error(q))

    def energy_from(self, e: Array) -> Array:
        """The energy term from the error ``e``: ``energy_weight`` · Σ |e|²."""
        bsz = e.shape[0]
        return self.spec_type.energy_weight * row_sum(np.square(e).reshape(bsz, -1))

    def magnitude(self, e: Array) -> Array:
        """|e| per constraint, (B, M)."""
        return np.abs(e) if e.ndim == 2 else norm(e)

    @abstractmethod
    def jacobian_velocity(self, q: Array, qdot: Array) -> Array:
        """J q̇, shaped like the error (the control Jacobian)."""

    @abstractmethod
    def jacobian_transpose(self, q: Array, w: Array, n_agents: int) -> Array:
        """Jᵀ w scattered to agents (B, N, d); ``w`` shaped like the error."""

    @abstractmethod
    def true_jacobian(self, q: Array, n_agents: int) -> Array:
        """∂e/∂q as a dense matrix (B, rows, N·d)."""

    # ------------------------------------------------------------------ observation
    def slot_rows(self, position: int, member: int) -> tuple[int, float]:
        """(row of :meth:`slot_error_rows`, sign) giving the error field of member number
        ``member`` of the group's constraint ``position``; default: one row per incidence."""
        return position * len(self.spec_type.member_fields) + member, 1.0

    def slot_error_rows(self, q: Array, error: Array | None, rows: Incidence) -> Array:
        """The error fields the observation builder places, (B, rows[, d]).

        Default: one row per incidence (``rows``, this group's, in formation order), from the
        member's own relative measurements by the type's compiled ``error_kernel``."""
        from formation_envs.constraints.dispatch import slot_errors  # needs the registry

        qa = gather(q, rows.agent)
        r1 = gather(q, rows.other1) - qa
        r2 = gather(q, rows.other2) - qa
        codes = np.full(len(rows.agent), kinds().index(self.spec_type.kind))
        e = slot_errors(codes, rows.is_vertex, rows.target, r1, r2)
        return e if self.spec_type.vector_error else e[..., 0]

    def kernel_table(self) -> tuple[Array, Array]:
        """The compiled step's rows of this group: members (M, 3) (the first member, then the
        ends of r1 and r2; an edge repeats its head) and the first member's slot target (M, 3),
        zero-padded."""
        cols = [np.asarray(getattr(self, f), dtype=np.int64) for f in self.spec_type.member_fields]
        members = np.stack((cols + [cols[-1]] * 3)[:3], axis=1)
        target = np.zeros((self.size, 3))
        flat = np.asarray(self.target, dtype=float).reshape(self.size, -1)
        target[:, : flat.shape[1]] = flat
        return members, target


@dataclass(frozen=True)
class Incidence:
    """Observation rows of one group: observing agent, other members, is_vertex, target (R, d)."""

    agent: Array
    other1: Array
    other2: Array
    is_vertex: Array
    target: Array


# --------------------------------------------------------------------------------------------
# Edge types (two members tail → head): shared geometry z = q_head − q_tail.
# --------------------------------------------------------------------------------------------


class EdgeSpec(ConstraintSpec):
    """A constraint on the edge vector ``z = q_head − q_tail`` (fields ``tail``, ``head``)."""

    member_fields: ClassVar[tuple[str, ...]] = ("tail", "head")
    #: the error field at the head end is ``head_sign`` × the tail's (−1: it points back)
    head_sign: ClassVar[float] = -1.0

    def observed_by(self, agent: int, dim: int) -> tuple[int, int, Array, bool]:
        tail, head = self.members
        other = head if agent == tail else tail
        return other, agent, self.slot_target(1.0 if agent == tail else -1.0, dim), False

    def slot_target(self, sign: float, dim: int) -> Array:
        """The slot target seen from an end: ``sign`` = +1 at the tail, −1 at the head."""
        return sign * np.asarray(self.target, dtype=float)


@dataclass(frozen=True)
class EdgeGroup(ConstraintGroup):
    """All constraints of one edge type, as arrays. ``target``: (E, d) or (E,)."""

    tail: Array
    head: Array
    target: Array

    @classmethod
    def from_specs(cls, specs: Sequence[ConstraintSpec]) -> EdgeGroup:
        return cls(
            tail=np.array([c.tail for c in specs], dtype=np.intp),
            head=np.array([c.head for c in specs], dtype=np.intp),
            target=np.array([c.target for c in specs], dtype=float),
        )

    @property
    def size(self) -> int:
        return int(self.tail.shape[0])

    @cached_property
    def _target_sq(self) -> Array:
        return self.target**2

    def edge_vectors(self, q: Array) -> Array:
        """z = (Bᵀ ⊗ I_d) q, shape (B, E, d)."""
        return gather(q, self.head) - gather(q, self.tail)

    def error(self, q: Array) -> Array:
        return self.error_from(self.edge_vectors(q))

    @abstractmethod
    def error_from(self, z: Array, z2: Array | None = None) -> Array:
        """The error from edge vectors ``z`` (B, E, d); ``z2`` = |z|² if already known."""

    def jacobian_velocity(self, q: Array, qdot: Array) -> Array:
        return self.edge_jacobian_velocity(self.edge_vectors(q), self.edge_vectors(qdot))

    @abstractmethod
    def edge_jacobian_velocity(self, z: Array, zdot: Array) -> Array:
        """J q̇ from the edge vectors and their rates."""

    def jacobian_transpose(self, q: Array, w: Array, n_agents: int) -> Array:
        f = self.edge_force(self.edge_vectors(q), w)
        return scatter_add(
            np.concatenate([f, -f], axis=1), np.concatenate([self.head, self.tail]), n_agents
        )

    @abstractmethod
    def edge_force(self, z: Array, w: Array) -> Array:
        """(∂e/∂z)ᵀ w per edge (B, E, d): the force on the head (the tail gets its negative)."""

    def true_jacobian(self, q: Array, n_agents: int) -> Array:
        z = self.edge_vectors(q)
        bsz, e_count, d = z.shape
        block = self.edge_block(z)
        rows = block.shape[2]
        jac = np.zeros((bsz, e_count, rows, n_agents, d))
        idx = np.arange(e_count)
        # fancy indices split by a slice put the edge axis first: (E, B, rows, d)
        jac[:, idx, :, self.head, :] += np.moveaxis(block, 1, 0)
        jac[:, idx, :, self.tail, :] -= np.moveaxis(block, 1, 0)
        return jac.reshape(bsz, e_count * rows, n_agents * d)

    @abstractmethod
    def edge_block(self, z: Array) -> Array:
        """∂e/∂z per edge, (B, E, rows, d)."""

    def slot_rows(self, position: int, member: int) -> tuple[int, float]:
        return position, (1.0 if member == 0 else self.spec_type.head_sign)

    def slot_error_rows(self, q: Array, error: Array | None, rows: Incidence) -> Array:
        """The group's own error e (one row per edge; the builder signs the head end)."""
        return self.error(q) if error is None else error


# --------------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------------

#: Every constraint type by kind, in registration (canonical) order.
REGISTRY: dict[str, type[ConstraintSpec]] = {}


def register(spec: type[ConstraintSpec]) -> type[ConstraintSpec]:
    """Add a constraint type to :data:`REGISTRY` (its kind must be new)."""
    kind = spec.kind
    if kind in REGISTRY and REGISTRY[kind] is not spec:
        raise ValueError(f"constraint kind {kind!r} is already registered by {REGISTRY[kind]}")
    spec.group_type.spec_type = spec
    REGISTRY[kind] = spec
    return spec


def kinds() -> tuple[str, ...]:
    """The registered kinds, in canonical order."""
    return tuple(REGISTRY)


__all__ = [
    "REGISTRY",
    "TINY",
    "ConstraintGroup",
    "ConstraintSpec",
    "EdgeGroup",
    "EdgeSpec",
    "Incidence",
    "einsum",
    "kinds",
    "register",
]

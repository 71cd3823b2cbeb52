"""Local observations: one layout, used by the envs, the baselines and the tests alike.

Agent i observes only its own velocity error and, for each constraint it belongs to, relative
measurements of the other members (what its paper controller needs). Every agent's vector has
the same length: ``max_degree`` constraint slots, unused ones zero with ``mask = 0``.

Vector of agent i = ``[ξ_i (d) | slot_0 | … | slot_{K−1}]`` with ξ_i = q̇_i − v*, and each slot

    =========  =====  ===========================================================
    field      width  meaning (from agent i's point of view)
    =========  =====  ===========================================================
    mask       1      1 if the slot holds a constraint
    kind       K      one-hot of the constraint type (columns: :attr:`ObservationLayout.kinds`)
    is_vertex  1      angle only: 1 if agent i is the angle's vertex
    target     d      displacement: desired q_j − q_i; distance: (d*, 0…); bearing:
                      desired unit(q_j − q_i); angle: (cos θ*, 0…)
    error      d      displacement: r₁ − target; distance: (|r₁|² − d*², 0…); bearing:
                      unit(r₁) − target; angle: (cos θ − cos θ*, 0…)
    r1, w1     d, d   position and velocity of the first other member relative to i
    r2, w2     d, d   the same for the second other member (three-member types, else 0)
    =========  =====  ===========================================================

With neighbour sensing (``neighbours=k``, docs/theory.md §11) the vector ends with k more slots
``[mask (1) | r (d) | w (d)]``: the k nearest other agents within the sensing radius, nearest
first, r = q_j − q_i and w = q̇_j − q̇_i (:func:`formation_envs.proximity.neighbour_block`), whether
or not they share a constraint with i.

For an angle the "others" are (b, c) when i is the vertex, and (vertex, the remaining member)
otherwise. Edge constraints put the other endpoint j in r1. Each type's module defines its
target and error fields (``observed_by``, ``error_kernel``); the table lists the original four.

The kind one-hot has one column per registered type in registration order, up to the last type
the formation uses and never fewer than :data:`BASE_KIND_COLUMNS` (the four original types): a
formation of the original types keeps the v0 layout (K = 4) whatever types are added later.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from formation_envs.constraints import KINDS, EdgeGroup, Incidence, gather
from formation_envs.constraints.dispatch import slot_errors
from formation_envs.formation import Formation

Array = np.ndarray

SLOT_FIELDS: tuple[str, ...] = (
    "mask",
    "kind",
    "is_vertex",
    "target",
    "error",
    "r1",
    "w1",
    "r2",
    "w2",
)
#: The kind one-hot's minimum width: the v0 layout's four columns (displacement, distance,
#: bearing, angle), kept for every formation of those types (module docstring).
BASE_KIND_COLUMNS = 4


@dataclass(frozen=True)
class ObservationLayout:
    """Named slices of an agent's observation vector (see the module docstring)."""

    dim: int
    max_degree: int
    n_kinds: int = BASE_KIND_COLUMNS
    neighbours: int = 0

    def __post_init__(self) -> None:
        if self.neighbours < 0:
            raise ValueError(f"neighbours must be ≥ 0, got {self.neighbours}")
        if not BASE_KIND_COLUMNS <= self.n_kinds <= len(KINDS):
            raise ValueError(
                f"n_kinds must lie in {BASE_KIND_COLUMNS}..{len(KINDS)} "
                f"(the registered types {KINDS}), got {self.n_kinds}"
            )

    @classmethod
    def for_formation(cls, formation: Formation, neighbours: int = 0) -> ObservationLayout:
        """The layout of ``formation``'s observations with ``neighbours`` nearest-agent slots
        (module docstring)."""
        last = max(KINDS.index(k) for k in formation.kinds)
        return cls(
            formation.dim,
            int(formation.degrees.max()),
            max(BASE_KIND_COLUMNS, last + 1),
            neighbours,
        )

    @property
    def kinds(self) -> tuple[str, ...]:
        """The types of the kind one-hot's columns."""
        return KINDS[: self.n_kinds]

    def width(self, name: str) -> int:
        return {"mask": 1, "kind": self.n_kinds, "is_vertex": 1}.get(name, self.dim)

    @cached_property
    def slot_offsets(self) -> dict[str, slice]:
        """Slices of each field inside one slot."""
        out, start = {}, 0
        for name in SLOT_FIELDS:
            out[name] = slice(start, start + self.width(name))
            start += self.width(name)
        return out

    @cached_property
    def slot_size(self) -> int:
        return sum(self.width(n) for n in SLOT_FIELDS)

    @cached_property
    def velocity_error(self) -> slice:
        """ξ_i = q̇_i − v*."""
        return slice(0, self.dim)

    @cached_property
    def slots(self) -> slice:
        """The constraint slots."""
        return slice(self.dim, self.dim + self.max_degree * self.slot_size)

    @cached_property
    def neighbour_size(self) -> int:
        """Width of one neighbour slot: mask, r, w."""
        return 1 + 2 * self.dim

    @cached_property
    def neighbour_slots(self) -> slice:
        """The neighbour slots (empty without neighbour sensing)."""
        return slice(self.slots.stop, self.size)

    @cached_property
    def size(self) -> int:
        return self.dim + self.max_degree * self.slot_size + self.neighbours * self.neighbour_size

    def without_neighbours(self) -> ObservationLayout:
        """The same layout without neighbour slots (what the compiled pass assembles)."""
        return ObservationLayout(self.dim, self.max_degree, self.n_kinds)

    def unpack_neighbours(self, obs: Array) -> dict[str, Array]:
        """The neighbour slots of ``obs`` (..., size): ``mask`` (..., k, 1), ``r``, ``w``
        (..., k, d)."""
        obs = np.asarray(obs)
        block = obs[..., self.neighbour_slots].reshape(
            *obs.shape[:-1], self.neighbours, self.neighbour_size
        )
        d = self.dim
        return {"mask": block[..., :1], "r": block[..., 1 : 1 + d], "w": block[..., 1 + d :]}

    def slot(self, k: int) -> slice:
        start = self.dim + k * self.slot_size
        return slice(start, start + self.slot_size)

    def unpack(self, obs: Array) -> dict[str, Array]:
        """Split ``obs`` (..., size) into ``velocity_error`` (..., d) and slot fields (…, K, w)."""
        obs = np.asarray(obs)
        slots = obs[..., self.slots].reshape(*obs.shape[:-1], self.max_degree, self.slot_size)
        out = {"velocity_error": obs[..., self.velocity_error]}
        for name, sl in self.slot_offsets.items():
            out[name] = slots[..., sl]
        return out


@dataclass(frozen=True)
class Incidences:
    """One row per (constraint, member agent): where its slot goes and whom it measures."""

    agent: Array  # (R,) observing agent
    slot: Array  # (R,) slot index in that agent's observation
    kind: Array  # (R,) index into KINDS
    is_vertex: Array  # (R,) bool
    other1: Array  # (R,)
    other2: Array  # (R,) == agent for edge constraints (so r2 = w2 = 0)
    target: Array  # (R, d) in the agent's frame (module docstring)
    constraint: Array  # (R,) index into formation.constraints


def build_incidences(formation: Formation) -> Incidences:
    """Tabulate the slots of every agent (done once per formation, not per step)."""
    d = formation.dim
    slot_count = np.zeros(formation.n_agents, dtype=np.intp)
    rows = []
    for ci, c in enumerate(formation.constraints):
        kind = KINDS.index(c.kind)
        for i in c.members:
            other1, other2, target, is_vertex = c.observed_by(i, d)
            rows.append((i, slot_count[i], kind, is_vertex, other1, other2, target, ci))
            slot_count[i] += 1
    cols = list(zip(*rows, strict=True))
    return Incidences(
        agent=np.array(cols[0], dtype=np.intp),
        slot=np.array(cols[1], dtype=np.intp),
        kind=np.array(cols[2], dtype=np.intp),
        is_vertex=np.array(cols[3], dtype=bool),
        other1=np.array(cols[4], dtype=np.intp),
        other2=np.array(cols[5], dtype=np.intp),
        target=np.array(cols[6], dtype=float),
        constraint=np.array(cols[7], dtype=np.intp),
    )


@dataclass(frozen=True)
class _FastPlan:
    """Index tables for building observations slot by slot, O(B·N·K) per step.

    Slot p = agent · K + slot of every agent (empty slots point at the agent itself, so their
    relative measurements are exactly 0). Its error field is a row of the stacked error rows of
    every group (``ConstraintGroup.slot_error_rows``, in formation order: one row per edge for
    edge groups, one per incidence otherwise), then a zero row, times ``err_sign`` (−1 for the
    head end of a displacement or bearing).
    """

    agent: Array  # (N·K,)
    other1: Array  # (N·K,)
    other2: Array | None  # (N·K,), None without three-member constraints (r2 = w2 = 0)
    edge_kinds: tuple[str, ...]  # edge groups (their errors come precomputed), formation order
    #: every group: (kind, its incidence rows, whether its error is among the precomputed ones)
    blocks: tuple[tuple[str, Incidence, bool], ...]
    err_index: Array  # (N·K,) row of the stacked errors
    err_sign: Array | None  # (N·K, 1) ±1, None when all +1
    scalar_error: bool  # every error row is a scalar: the error field is (e, 0, …)
    templates: dict  # dtype -> (N, size) static part of every observation


def _fast_plan(
    formation: Formation, inc: Incidences, layout: ObservationLayout, static: Array
) -> _FastPlan:
    n, k = formation.n_agents, layout.max_degree
    groups = formation.groups
    edge_kinds = tuple(kd for kd, g in groups.items() if isinstance(g, EdgeGroup))
    start, offset, blocks = 0, {}, []
    for kd, g in groups.items():
        rows = np.flatnonzero(inc.kind == KINDS.index(kd))
        blocks.append(
            (
                kd,
                Incidence(
                    agent=inc.agent[rows],
                    other1=inc.other1[rows],
                    other2=inc.other2[rows],
                    is_vertex=inc.is_vertex[rows],
                    target=inc.target[rows],
                ),
                kd in edge_kinds,
            )
        )
        offset[kd] = start
        start += g.size if isinstance(g, EdgeGroup) else len(rows)
    zero = start
    position = {}  # constraint index -> position in its group
    for order in formation._order.values():
        for j, ci in enumerate(order.tolist()):
            position[ci] = j
    dest = inc.agent * k + inc.slot
    agent = np.repeat(np.arange(n, dtype=np.intp), k)
    other1, other2 = agent.copy(), agent.copy()
    other1[dest], other2[dest] = inc.other1, inc.other2
    err_index = np.full(n * k, zero, dtype=np.intp)
    err_sign = np.ones(n * k)
    for r in range(len(inc.agent)):  # construction only: O(R)
        ci = int(inc.constraint[r])
        c = formation.constraints[ci]
        member = c.members.index(int(inc.agent[r]))
        row, sign = groups[c.kind].slot_rows(position[ci], member)
        err_index[dest[r]] = offset[c.kind] + row
        err_sign[dest[r]] = sign
    template = np.zeros((n, layout.size))
    slots = template[:, layout.slots].reshape(n, k, layout.slot_size)
    slots[inc.agent, inc.slot] = static
    template[:, layout.slots] = slots.reshape(n, -1)
    has_other2 = bool(np.any(inc.other2 != inc.agent))
    return _FastPlan(
        agent=agent,
        other1=other1,
        other2=other2 if has_other2 else None,
        edge_kinds=edge_kinds,
        blocks=tuple(blocks),
        err_index=err_index,
        err_sign=None if np.all(err_sign == 1.0) else err_sign[:, None],
        scalar_error=not any(g.spec_type.vector_error for g in groups.values())
        and np.all(err_sign == 1.0),
        templates={
            np.dtype(np.float64): template,
            np.dtype(np.float32): template.astype(np.float32),
        },
    )


class ObservationBuilder:
    """Builds all agents' observations for a batch in one vectorised pass."""

    def __init__(self, formation: Formation) -> None:
        self.formation = formation
        self.inc = build_incidences(formation)
        self.layout = ObservationLayout.for_formation(formation)
        inc, lay = self.inc, self.layout
        # static part of every slot (mask, kind, is_vertex, target)
        static = np.zeros((len(inc.agent), lay.slot_size))
        off = lay.slot_offsets
        static[:, off["mask"]] = 1.0
        static[np.arange(len(inc.agent)), off["kind"].start + inc.kind] = 1.0
        static[:, off["is_vertex"]] = inc.is_vertex[:, None]
        static[:, off["target"]] = inc.target
        self._static = static

        self._plan = _fast_plan(formation, self.inc, self.layout, static)

    def relative(self, q: Array, qdot: Array) -> tuple[Array, Array, Array, Array]:
        """r1, w1, r2, w2 per incidence row, each (B, R, d)."""
        inc = self.inc
        qa, va = gather(q, inc.agent), gather(qdot, inc.agent)
        return (
            gather(q, inc.other1) - qa,
            gather(qdot, inc.other1) - va,
            gather(q, inc.other2) - qa,
            gather(qdot, inc.other2) - va,
        )

    def build(
        self,
        q: Array,
        qdot: Array,
        target_velocity: Array,
        relative: tuple[Array, Array, Array, Array] | None = None,
        dtype: np.dtype | type = np.float64,
    ) -> Array:
        """Observations (B, N, size) from true or perturbed measurements.

        ``relative`` optionally replaces the measured (r1, w1, r2, w2), e.g. with noise added.
        ``dtype``: of the result (computed in float64 either way).
        """
        if relative is not None:
            return self.build_generic(q, qdot, target_velocity, relative).astype(dtype, copy=False)
        groups = self.formation.groups
        errors = [groups[kind].error(q) for kind in self._plan.edge_kinds]
        xi = qdot - target_velocity[:, None, :]
        return self.build_from_errors(q, qdot, xi, errors, dtype)

    def build_from_errors(
        self,
        q: Array,
        qdot: Array,
        xi: Array,
        errors: list[Array],
        dtype: np.dtype | type = np.float64,
        out: Array | None = None,
    ) -> Array:
        """Observations from quantities already at hand (the simulator's step cache).

        ``xi`` = q̇ − v* (B, N, d); ``errors``: the error e of every edge group, in formation
        order. Relative measurements are gathered per slot and written straight into the
        result; an edge's error is computed once and seen as ±e from its two ends.
        ``out``: a C-contiguous (B, N, size) array of ``dtype`` to fill instead of a new one.
        """
        plan, lay = self._plan, self.layout
        bsz, n, d = q.shape
        k, size = lay.max_degree, lay.size
        obs = np.empty((bsz, n, size), dtype=dtype) if out is None else out
        obs[...] = plan.templates[np.dtype(dtype)]
        obs[..., lay.velocity_error] = xi
        slots = obs[..., lay.slots].reshape(bsz, n, k, lay.slot_size)
        off = lay.slot_offsets
        shape = (bsz, n, k, d)
        # [r1 | w1] (and [r2 | w2]) are adjacent fields: gather the joint state [q | q̇] once
        # per slot and write 2d contiguous numbers per slot (wide copies are the cheap ones)
        state = np.concatenate([q, qdot], axis=-1)
        own = gather(state, plan.agent)
        rw1 = slice(off["r1"].start, off["w1"].stop)
        slots[..., rw1] = (gather(state, plan.other1) - own).reshape(bsz, n, k, 2 * d)
        if plan.other2 is not None:
            rw2 = slice(off["r2"].start, off["w2"].stop)
            slots[..., rw2] = (gather(state, plan.other2) - own).reshape(bsz, n, k, 2 * d)
        err_field = slots[..., off["error"]]
        rows = self._error_rows(q, errors)
        if plan.scalar_error:  # scalar errors only: (e, 0, …), no sign
            stacked = np.concatenate(rows + [np.zeros((bsz, 1))], axis=1)
            err_field[..., 0] = np.take(stacked, plan.err_index, axis=1).reshape(bsz, n, k)
            return obs
        blocks = []
        for e in rows:
            if e.ndim == 2:  # scalar rows: (e, 0, …)
                field = np.zeros((*e.shape, d))
                field[..., 0] = e
                e = field
            blocks.append(e)
        blocks.append(np.zeros((bsz, 1, d)))
        placed = np.take(np.concatenate(blocks, axis=1), plan.err_index, axis=1)
        if plan.err_sign is None:
            err_field[...] = placed.reshape(shape)
        else:
            np.multiply(placed.reshape(shape), plan.err_sign.reshape(n, k, 1), out=err_field)
        return obs

    def _error_rows(self, q: Array, errors: list[Array]) -> list[Array]:
        """Every group's error rows (``slot_error_rows``), formation order; the edge groups'
        errors ``errors`` are reused."""
        groups, precomputed = self.formation.groups, iter(errors)
        return [
            groups[kd].slot_error_rows(q, next(precomputed) if reuse else None, rows)
            for kd, rows, reuse in self._plan.blocks
        ]

    def build_generic(
        self,
        q: Array,
        qdot: Array,
        target_velocity: Array,
        relative: tuple[Array, Array, Array, Array] | None = None,
    ) -> Array:
        """The reference implementation: every slot from its own relative measurements."""
        inc, lay = self.inc, self.layout
        bsz, n, d = q.shape
        r1, w1, r2, w2 = self.relative(q, qdot) if relative is None else relative
        rows = np.broadcast_to(self._static, (bsz, *self._static.shape)).copy()
        off = lay.slot_offsets
        rows[..., off["error"]] = slot_errors(inc.kind, inc.is_vertex, inc.target, r1, r2)
        rows[..., off["r1"]] = r1
        rows[..., off["w1"]] = w1
        rows[..., off["r2"]] = r2
        rows[..., off["w2"]] = w2
        obs = np.zeros((bsz, n, lay.size))
        obs[..., lay.velocity_error] = qdot - target_velocity[:, None, :]
        slots = obs[..., lay.slots].reshape(bsz, n, lay.max_degree, lay.slot_size)
        slots[:, inc.agent, inc.slot] = rows
        obs[..., lay.slots] = slots.reshape(bsz, n, -1)
        return obs

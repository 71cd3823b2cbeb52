"""Local observations: one layout, used by the envs, the baselines and the tests alike.

Agent i observes only its own velocity error and, for each constraint it belongs to, relative
measurements of the other members (what its paper controller needs). Every agent's vector has
the same length: ``max_degree`` constraint slots, unused ones zero with ``mask = 0``.

Vector of agent i = ``[ξ_i (d) | slot_0 | … | slot_{K−1}]`` with ξ_i = q̇_i − v*, and each slot

    =========  =====  ===========================================================
    field      width  meaning (from agent i's point of view)
    =========  =====  ===========================================================
    mask       1      1 if the slot holds a constraint
    kind       4      one-hot: displacement, distance, bearing, angle
    is_vertex  1      angle only: 1 if agent i is the angle's vertex
    target     d      displacement: desired q_j − q_i; distance: (d*, 0…); bearing:
                      desired unit(q_j − q_i); angle: (cos θ*, 0…)
    error      d      displacement: r₁ − target; distance: (|r₁|² − d*², 0…); bearing:
                      unit(r₁) − target; angle: (cos θ − cos θ*, 0…)
    r1, w1     d, d   position and velocity of the first other member relative to i
    r2, w2     d, d   the same for the second other member (angles only, else 0)
    =========  =====  ===========================================================

For an angle the "others" are (b, c) when i is the vertex, and (vertex, the remaining member)
otherwise. Edge constraints put the other endpoint j in r1.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from formation_envs.constraints import KINDS, Angle, Bearing, Displacement, members
from formation_envs.formation import Formation

Array = np.ndarray

SLOT_FIELDS: tuple[str, ...] = ("mask", "kind", "is_vertex", "target", "error", "r1", "w1", "r2", "w2")
_TINY = 1e-12


@dataclass(frozen=True)
class ObservationLayout:
    """Named slices of an agent's observation vector (see the module docstring)."""

    dim: int
    max_degree: int

    def width(self, name: str) -> int:
        return {"mask": 1, "kind": len(KINDS), "is_vertex": 1}.get(name, self.dim)

    @cached_property
    def slot_offsets(self) -> dict[str, slice]:
        """Slices of each field inside one slot."""
        out, start = {}, 0
        for name in SLOT_FIELDS:
            out[name] = slice(start, start + self.width(name))
            start += self.width(name)
        return out

    @property
    def slot_size(self) -> int:
        return sum(self.width(n) for n in SLOT_FIELDS)

    @property
    def velocity_error(self) -> slice:
        """ξ_i = q̇_i − v*."""
        return slice(0, self.dim)

    @property
    def slots(self) -> slice:
        return slice(self.dim, self.size)

    @property
    def size(self) -> int:
        return self.dim + self.max_degree * self.slot_size

    def slot(self, k: int) -> slice:
        start = self.dim + k * self.slot_size
        return slice(start, start + self.slot_size)

    def unpack(self, obs: Array) -> dict[str, Array]:
        """Split ``obs`` (..., size) into ``velocity_error`` (..., d) and slot fields (..., K, w)."""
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
        for i in members(c):
            target = np.zeros(d)
            if isinstance(c, Angle):
                a, b, cc = members(c)
                others = (b, cc) if i == a else (a, cc if i == b else b)
                target[0] = np.cos(c.target)
            else:
                sign = 1.0 if i == c.tail else -1.0  # target points from i to the other end
                others = (c.head if i == c.tail else c.tail, i)
                if isinstance(c, Displacement | Bearing):
                    target[:] = sign * np.asarray(c.target, dtype=float)
                else:
                    target[0] = c.target
            rows.append((i, slot_count[i], kind, isinstance(c, Angle) and i == c.vertex, *others,
                         target, ci))
            slot_count[i] += 1
    cols = list(zip(*rows))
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


def _unit(x: Array) -> Array:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), _TINY)


def slot_error(layout_dim: int, kind: Array, is_vertex: Array, target: Array, r1: Array,
               r2: Array) -> Array:
    """The ``error`` field from relative measurements, batched over leading axes (…, R)."""
    err = np.zeros(r1.shape[:-1] + (layout_dim,))
    disp, dist, bear, ang = (kind == k for k in range(len(KINDS)))
    err[..., disp, :] = (r1 - target)[..., disp, :]
    err[..., dist, 0] = np.sum(r1**2, axis=-1)[..., dist] - target[..., dist, 0] ** 2
    err[..., bear, :] = (_unit(r1) - target)[..., bear, :]
    if np.any(ang):
        # vertex: cos ∠(r1, r2); otherwise the vertex sits at r1: cos ∠(−r1, r2 − r1)
        va = np.where(is_vertex[:, None], r1, -r1)
        vb = np.where(is_vertex[:, None], r2, r2 - r1)
        cos = np.sum(_unit(va) * _unit(vb), axis=-1)
        err[..., ang, 0] = (cos - target[..., 0])[..., ang]
    return err


class ObservationBuilder:
    """Builds all agents' observations for a batch in one vectorised pass."""

    def __init__(self, formation: Formation) -> None:
        self.formation = formation
        self.inc = build_incidences(formation)
        self.layout = ObservationLayout(formation.dim, int(formation.degrees.max()))
        inc, lay = self.inc, self.layout
        # static part of every slot (mask, kind, is_vertex, target)
        static = np.zeros((len(inc.agent), lay.slot_size))
        off = lay.slot_offsets
        static[:, off["mask"]] = 1.0
        static[np.arange(len(inc.agent)), off["kind"].start + inc.kind] = 1.0
        static[:, off["is_vertex"]] = inc.is_vertex[:, None]
        static[:, off["target"]] = inc.target
        self._static = static

    def relative(self, q: Array, qdot: Array) -> tuple[Array, Array, Array, Array]:
        """r1, w1, r2, w2 per incidence row, each (B, R, d)."""
        inc = self.inc
        qa, va = q[:, inc.agent], qdot[:, inc.agent]
        return (q[:, inc.other1] - qa, qdot[:, inc.other1] - va,
                q[:, inc.other2] - qa, qdot[:, inc.other2] - va)

    def build(self, q: Array, qdot: Array, target_velocity: Array,
              relative: tuple[Array, Array, Array, Array] | None = None) -> Array:
        """Observations (B, N, size) from true or perturbed measurements.

        ``relative`` optionally replaces the measured (r1, w1, r2, w2), e.g. with noise added.
        """
        inc, lay = self.inc, self.layout
        bsz, n, d = q.shape
        r1, w1, r2, w2 = self.relative(q, qdot) if relative is None else relative
        rows = np.broadcast_to(self._static, (bsz, *self._static.shape)).copy()
        off = lay.slot_offsets
        rows[..., off["error"]] = slot_error(d, inc.kind, inc.is_vertex, inc.target, r1, r2)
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

"""Formation constraints (SPEC §2): the four types and their batched kernels.

Every kernel takes positions ``q`` shaped ``(B, N, d)`` (``B`` formations at once) and works on
index arrays, so one call costs O(B·(N + E)) with no per-agent Python loop.

Symbols (SPEC §2): edge vector ``z_j = q_head − q_tail``; bearing ``s_j = z_j/|z_j|``;
projector ``P_s = I − s sᵀ``; angle ``l = (a, b, c)`` at vertex ``a`` between ``b`` and ``c``,
``cos θ_l = s_abᵀ s_ac``.

For each type the module gives the error ``e``, the energy term of ``H``, the control Jacobian
``J`` applied to a velocity (``J q̇``) and its transpose applied to a per-constraint force
(``Jᵀ w``, scattered to agents). With these the energy gradient is exactly ``Jᵀ e``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar

import numpy as np

Array = np.ndarray

#: Below this length an edge has no defined bearing (and a vertex no defined angle).
_TINY = 1e-12

try:  # ``np.einsum`` without its Python wrapper: with ``optimize=False`` (the default) the
    # wrapper calls exactly this, so the numbers are the same; it saves ~1 µs per call (H6)
    from numpy._core.multiarray import c_einsum as einsum
except ImportError:  # pragma: no cover - other numpy layouts
    einsum = np.einsum


@dataclass(frozen=True)
class Displacement:
    """Relative-position constraint ``z_j = q_head − q_tail → target`` (a vector in R^d)."""

    tail: int
    head: int
    target: tuple[float, ...] | None = None
    kind: ClassVar[str] = "displacement"


@dataclass(frozen=True)
class Distance:
    """Distance constraint ``|q_head − q_tail| → target`` (the distance d*, not its square)."""

    tail: int
    head: int
    target: float | None = None
    kind: ClassVar[str] = "distance"


@dataclass(frozen=True)
class Bearing:
    """Bearing constraint ``s_j = unit(q_head − q_tail) → target`` (a unit vector in R^d)."""

    tail: int
    head: int
    target: tuple[float, ...] | None = None
    kind: ClassVar[str] = "bearing"


@dataclass(frozen=True)
class Angle:
    """Angle constraint: the angle θ at agent ``vertex`` between ``b`` and ``c`` → target (rad)."""

    vertex: int
    b: int
    c: int
    target: float | None = None
    kind: ClassVar[str] = "angle"


Constraint = Displacement | Distance | Bearing | Angle
CONSTRAINT_TYPES: tuple[type, ...] = (Displacement, Distance, Bearing, Angle)
KINDS: tuple[str, ...] = tuple(t.kind for t in CONSTRAINT_TYPES)


def members(c: Constraint) -> tuple[int, ...]:
    """The agents a constraint involves (vertex first for angles)."""
    if isinstance(c, Angle):
        return (c.vertex, c.b, c.c)
    return (c.tail, c.head)


# --------------------------------------------------------------------------------------------
# Scatter: sum per-constraint forces onto agents, O(B·E·d).
# --------------------------------------------------------------------------------------------


def scatter_add(values: Array, index: Array, n_agents: int) -> Array:
    """``out[b, i] = Σ_{k: index[k] = i} values[b, k]`` for ``values`` of shape ``(B, K, d)``."""
    bsz, k, d = values.shape
    if k == 0:
        return np.zeros((bsz, n_agents, d))
    flat = (np.arange(bsz)[:, None] * n_agents + index[None, :]).ravel()
    out = np.empty((bsz * n_agents, d))
    vals = values.reshape(bsz * k, d)
    for axis in range(d):  # d ≤ 3: a loop over coordinates, not agents
        out[:, axis] = np.bincount(flat, weights=vals[:, axis], minlength=bsz * n_agents)
    return out.reshape(bsz, n_agents, d)


def _norm(x: Array) -> Array:
    return np.sqrt(einsum("...i,...i->...", x, x))


def row_sum(x: Array) -> Array:
    """``np.sum(x, axis=1)`` for (B, K), bit for bit. numpy sums fewer than 8 numbers left to
    right, so for many short rows adding column by column gives the same numbers, faster."""
    bsz, k = x.shape
    if bsz < 64 or not 1 < k < 8:
        return np.add.reduce(x, axis=1)  # = x.sum(axis=1), without the method's wrapper
    out = x[:, 0] + x[:, 1]
    for j in range(2, k):  # fewer than 8 columns, each vectorised over the batch
        out += x[:, j]
    return out


def gather(q: Array, index: Array) -> Array:
    """``q[:, index]`` as a C-contiguous ``(B, K, d)`` array (``np.take``: faster than fancy
    indexing, and its layout does not depend on B, so later reductions are the same per row
    whatever the batch size)."""
    return q.take(index, axis=1)


def _project(s: Array, x: Array) -> Array:
    """``P_s x = x − s (sᵀx)`` for batched unit vectors ``s``."""
    return x - s * einsum("...i,...i->...", s, x)[..., None]


# --------------------------------------------------------------------------------------------
# Edge constraints (displacement, distance, bearing): index arrays tail, head of length E.
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EdgeGroup:
    """All constraints of one edge type, as arrays. ``target``: (E, d) or (E,)."""

    kind: str
    tail: Array
    head: Array
    target: Array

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
        """e: displacement z − z* (B,E,d); distance |z|² − d*² (B,E); bearing s − s* (B,E,d)."""
        return self.error_from(self.edge_vectors(q))

    def error_from(self, z: Array, z2: Array | None = None) -> Array:
        """The error from edge vectors ``z`` (B, E, d); ``z2`` = |z|² if already known."""
        if self.kind == "displacement":
            return z - self.target
        if self.kind == "distance":
            return (einsum("bei,bei->be", z, z) if z2 is None else z2) - self._target_sq
        return (
            z / np.maximum(_norm(z) if z2 is None else np.sqrt(z2), _TINY)[..., None] - self.target
        )

    def energy(self, q: Array) -> Array:
        """Energy term of H per formation (B,): ½Σ|z̄|², ¼Σe², ½Σ|e|²."""
        return self.energy_from(self.error(q))

    def energy_from(self, e: Array) -> Array:
        """The energy term from the error ``e`` (see :meth:`energy`)."""
        bsz = e.shape[0]
        sq = np.square(e).reshape(bsz, -1)
        return (0.25 if self.kind == "distance" else 0.5) * row_sum(sq)

    def magnitude(self, e: Array) -> Array:
        """|e| per constraint, (B, E)."""
        return np.abs(e) if e.ndim == 2 else _norm(e)

    def jacobian_velocity(self, q: Array, qdot: Array) -> Array:
        """J q̇: displacement ż (B,E,d); distance zᵀż = R^d q̇ (B,E); bearing P_s ż/|z| (B,E,d)."""
        z = self.edge_vectors(q)
        zdot = self.edge_vectors(qdot)
        if self.kind == "displacement":
            return zdot
        if self.kind == "distance":
            return einsum("bei,bei->be", z, zdot)
        r = np.maximum(_norm(z), _TINY)
        return _project(z / r[..., None], zdot) / r[..., None]

    def jacobian_transpose(self, q: Array, w: Array, n_agents: int) -> Array:
        """Jᵀ w scattered to agents (B,N,d); ``w`` shaped like the error."""
        z = self.edge_vectors(q)
        if self.kind == "displacement":
            f = w
        elif self.kind == "distance":
            f = z * w[..., None]
        else:
            r = np.maximum(_norm(z), _TINY)
            f = _project(z / r[..., None], w) / r[..., None]
        return scatter_add(
            np.concatenate([f, -f], axis=1), np.concatenate([self.head, self.tail]), n_agents
        )

    def true_jacobian(self, q: Array, n_agents: int) -> Array:
        """∂e/∂q as a dense matrix (B, rows, N·d), rows = E·d or E (distance: 2R^d)."""
        z = self.edge_vectors(q)
        bsz, e_count, d = z.shape
        if self.kind == "displacement":
            block = np.broadcast_to(np.eye(d), (bsz, e_count, d, d))
        elif self.kind == "distance":
            block = 2.0 * z[:, :, None, :]
        else:
            r = np.maximum(_norm(z), _TINY)
            s = z / r[..., None]
            block = (np.eye(d) - s[..., :, None] * s[..., None, :]) / r[..., None, None]
        rows = block.shape[2]
        jac = np.zeros((bsz, e_count, rows, n_agents, d))
        idx = np.arange(e_count)
        # fancy indices split by a slice put the edge axis first: (E, B, rows, d)
        jac[:, idx, :, self.head, :] += np.moveaxis(block, 1, 0)
        jac[:, idx, :, self.tail, :] -= np.moveaxis(block, 1, 0)
        return jac.reshape(bsz, e_count * rows, n_agents * d)


# --------------------------------------------------------------------------------------------
# Angle constraints: index arrays vertex, b, c of length M.
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AngleGroup:
    """All angle constraints as arrays; ``target`` holds cos θ* (M,)."""

    vertex: Array
    b: Array
    c: Array
    target: Array
    kind: ClassVar[str] = "angle"

    @property
    def size(self) -> int:
        return int(self.vertex.shape[0])

    def _geometry(self, q: Array) -> tuple[Array, Array, Array, Array, Array, Array]:
        """s_ab, s_ac, |q_b − q_a|, |q_c − q_a|, g_b, g_c (SPEC §2 angle row)."""
        qa = gather(q, self.vertex)
        zab = gather(q, self.b) - qa
        zac = gather(q, self.c) - qa
        rab = np.maximum(_norm(zab), _TINY)
        rac = np.maximum(_norm(zac), _TINY)
        sab = zab / rab[..., None]
        sac = zac / rac[..., None]
        gb = _project(sab, sac) / rab[..., None]
        gc = _project(sac, sab) / rac[..., None]
        return sab, sac, rab, rac, gb, gc

    def cosine(self, q: Array) -> Array:
        """cos θ_l = s_abᵀ s_ac, shape (B, M)."""
        sab, sac, *_ = self._geometry(q)
        return einsum("bmi,bmi->bm", sab, sac)

    def error(self, q: Array) -> Array:
        """e_l = cos θ_l − cos θ_l*, shape (B, M)."""
        return self.cosine(q) - self.target

    def energy(self, q: Array) -> Array:
        """½ Σ e_l² per formation (B,)."""
        return self.energy_from(self.error(q))

    def energy_from(self, e: Array) -> Array:
        """½ Σ e_l² from the error ``e`` (B, M)."""
        return 0.5 * row_sum(np.square(e))

    def magnitude(self, e: Array) -> Array:
        """|e_l|, (B, M)."""
        return np.abs(e)

    def jacobian_velocity(self, q: Array, qdot: Array) -> Array:
        """R^a q̇ = g_b·(q̇_b − q̇_a) + g_c·(q̇_c − q̇_a), shape (B, M)."""
        *_, gb, gc = self._geometry(q)
        va = gather(qdot, self.vertex)
        return einsum("bmi,bmi->bm", gb, gather(qdot, self.b) - va) + einsum(
            "bmi,bmi->bm", gc, gather(qdot, self.c) - va
        )

    def jacobian_transpose(self, q: Array, w: Array, n_agents: int) -> Array:
        """(R^a)ᵀ w scattered to agents (B, N, d)."""
        *_, gb, gc = self._geometry(q)
        fb = gb * w[..., None]
        fc = gc * w[..., None]
        return scatter_add(
            np.concatenate([-(fb + fc), fb, fc], axis=1),
            np.concatenate([self.vertex, self.b, self.c]),
            n_agents,
        )

    def true_jacobian(self, q: Array, n_agents: int) -> Array:
        """∂e/∂q = R^a as a dense matrix (B, M, N·d)."""
        *_, gb, gc = self._geometry(q)
        bsz, m, d = gb.shape
        jac = np.zeros((bsz, m, n_agents, d))
        idx = np.arange(m)
        jac[:, idx, self.vertex, :] -= gb + gc  # adjacent fancy indices keep (B, M, d)
        jac[:, idx, self.b, :] += gb
        jac[:, idx, self.c, :] += gc
        return jac.reshape(bsz, m, n_agents * d)


Group = EdgeGroup | AngleGroup

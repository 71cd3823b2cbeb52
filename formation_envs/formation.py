"""Formation specifications: validated constraints, batched errors, energies, rigidity (theory §5).

A :class:`Formation` is a frozen description of N agents in R^d and their constraints. On
construction it checks the spec (indices, duplicates, unit bearings, angles in (0, π), finite
numbers, supported dimension) and finds a configuration that realises every target; targets that
no configuration attains raise ``ValueError`` naming the constraints that cannot be met.

Its batched methods take positions ``q`` shaped ``(B, N, d)`` (or ``(N, d)``, treated as B = 1).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, fields, replace
from functools import cached_property

import numpy as np
from scipy.optimize import least_squares

from formation_envs.constraints import (
    REGISTRY,
    Constraint,
    ConstraintSpec,
    Group,
    members,
)

Array = np.ndarray

#: A realisation must meet every target to this accuracy (max |e|).
REALISATION_TOL = 1e-6
#: Largest magnitude of a displacement, distance or bearing target (squares stay finite).
MAX_TARGET = 1e100
#: Relative singular-value threshold for the rank of the rigidity matrix.
RANK_RTOL = 1e-8
#: Above this many degrees of freedom dN, rigidity is first certified sparsely (no dense SVD).
SPARSE_RIGIDITY_DOF = 400
#: Above this many degrees of freedom dN, realisation uses sparse least squares (LSMR).
SPARSE_REALISATION_DOF = 100
#: Up to this many degrees of freedom dN, realisation tries a random start before the
#: constructive one (:meth:`Formation._realise`).
RANDOM_FIRST_DOF = 24

# Which trivial motions each type is invariant to: (rotation, scaling); translation always.
_INVARIANCE = {k: (t.rotation_invariant, t.scaling_invariant) for k, t in REGISTRY.items()}
#: The power of length in each type's error (distance: |z|² − d*²); used to judge "met" in the
#: formation's own units, so tiny or huge formations are held to the same relative accuracy.
_LENGTH_POWER = {k: t.length_power for k, t in REGISTRY.items()}


@dataclass(frozen=True)
class RigidityReport:
    """Infinitesimal rigidity at a realisation (docs/theory.md §5).

    ``rank`` of the stacked constraint Jacobian ∂e/∂q, ``required_rank`` = dN − (dimension of the
    motions every constraint is invariant to), ``is_rigid`` = rank == required_rank.
    """

    rank: int
    required_rank: int
    is_rigid: bool
    n_constraints: int
    trivial_motions: int
    degrees_of_freedom: int

    def __str__(self) -> str:
        state = "rigid" if self.is_rigid else "NOT rigid"
        return (
            f"{state}: rank {self.rank} of required {self.required_rank} "
            f"(dN = {self.degrees_of_freedom}, trivial motions = {self.trivial_motions}, "
            f"{self.n_constraints} constraints)"
        )


def _as_batch(q: Array) -> Array:
    q = np.asarray(q, dtype=float)
    return q[None] if q.ndim == 2 else q


def _describe(c: Constraint) -> str:
    return c.describe()


class Formation:
    """N agents in R^d with constraints of the registered types (displacement, distance, …).

    Args:
        n_agents: N.
        dim: d (2 or 3; some types, e.g. angles, need d = 2).
        constraints: constraint objects with targets in the conventions of docs/theory.md
            (displacement z* = q_head − q_tail; distance d* (not squared); bearing unit s*;
            angle θ* in radians).
        reference_positions: optional ``(N, d)`` configuration known to realise the targets;
            when omitted one is found by least squares.
    """

    def __init__(
        self,
        n_agents: int,
        dim: int,
        constraints: Iterable[Constraint],
        *,
        reference_positions: Array | None = None,
    ) -> None:
        self.n_agents = int(n_agents)
        self.dim = int(dim)
        self.constraints: tuple[Constraint, ...] = tuple(constraints)
        self._validate()
        self.groups: dict[str, Group] = self._build_groups()
        self.reference_positions = self._realise(reference_positions)

    # ---------------------------------------------------------------- construction helpers
    @classmethod
    def from_shape(cls, positions: Array, constraints: Iterable[Constraint]) -> Formation:
        """Fill every target from a reference shape ``positions`` ``(N, d)``.

        Constraints are given without targets (``Distance(0, 1)``); a given target is replaced.
        """
        pos = np.asarray(positions, dtype=float)
        if pos.ndim != 2:
            raise ValueError(f"positions must be (n_agents, dim), got shape {pos.shape}")
        if not np.all(np.isfinite(pos)):
            raise ValueError("positions must be finite")
        n, d = pos.shape
        filled = []
        for c in constraints:
            _check_type(c)
            _check_indices(c, n)
            filled.append(c.with_target_from(pos))
        return cls(n, d, filled, reference_positions=pos)

    def _validate(self) -> None:
        n, d = self.n_agents, self.dim
        if n < 2:
            raise ValueError(f"a formation needs at least 2 agents, got n_agents={n}")
        if d not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {d}")
        if not self.constraints:
            raise ValueError("a formation needs at least one constraint")
        seen: dict[tuple, Constraint] = {}
        for c in self.constraints:
            _check_type(c)
            _check_indices(c, n)
            if c.target is None:
                raise ValueError(
                    f"{_describe(c)} has no target; give one, or use Formation.from_shape"
                )
            c.validate(d)
            key = c.key()
            tgt = np.asarray(c.target, dtype=float)
            if np.any(np.isfinite(tgt) & (np.abs(tgt) > MAX_TARGET)):  # squares stay finite
                raise ValueError(f"{_describe(c)}: target magnitude must be ≤ {MAX_TARGET:g}")
            if key in seen:
                raise ValueError(
                    f"duplicate constraint: {_describe(c)} repeats {_describe(seen[key])}"
                )
            seen[key] = c

    def _build_groups(self) -> dict[str, Group]:
        groups: dict[str, Group] = {}
        for kind, spec in REGISTRY.items():  # canonical order
            cs = [c for c in self.constraints if c.kind == kind]
            if cs:
                groups[kind] = spec.group_type.from_specs(cs)
        return groups

    # ---------------------------------------------------------------- realisation
    def _residual(self, flat: Array) -> Array:
        q = flat.reshape(1, self.n_agents, self.dim) * self._unit
        return self.error_vector(q)[0] * self._row_weights

    def _residual_jac(self, flat: Array) -> Array:
        q = flat.reshape(1, self.n_agents, self.dim) * self._unit
        jac = self.jacobian(q)[0] * (self._row_weights * self._unit)[:, None]
        if self.n_agents * self.dim > SPARSE_REALISATION_DOF:
            import scipy.sparse as sp

            return sp.csr_matrix(jac)
        return jac

    def _solve(self, x0: Array) -> Array:
        """Least squares from ``x0`` (N·d, in the formation's units); the solution ``(N, d)``."""
        large = self.n_agents * self.dim > SPARSE_REALISATION_DOF
        sol = least_squares(
            self._residual,
            x0 / self._unit,
            jac=self._residual_jac,
            method="trf",
            xtol=1e-15,
            ftol=1e-15,
            gtol=1e-15,
            **({"tr_solver": "lsmr", "max_nfev": 200} if large else {}),
        )
        return sol.x.reshape(self.n_agents, self.dim) * self._unit

    def _realise(self, given: Array | None) -> Array:
        """A configuration that meets every target with distinct agent positions.

        Starts, in order: ``given`` (returned as is if it already realises the targets), a
        constructive start (:meth:`_sequential_start`, which scales to hundreds of agents; for
        formations of at most :data:`RANDOM_FIRST_DOF` degrees of freedom one random start is
        tried before it, which keeps their long-standing realisations), then random starts;
        each is polished by least squares (sparse above :data:`SPARSE_REALISATION_DOF`). A
        realisation counts when every constraint is met (:meth:`_unmet`) and no two agents
        coincide.
        """
        n, d = self.n_agents, self.dim
        if given is not None:
            pos = np.asarray(given, dtype=float)
            if pos.shape != (n, d):
                raise ValueError(f"reference_positions must have shape {(n, d)}, got {pos.shape}")
            if not np.all(np.isfinite(pos)) or np.any(np.abs(pos) > MAX_TARGET):
                raise ValueError(
                    f"reference_positions must be finite numbers of magnitude ≤ {MAX_TARGET:g}"
                )
            if not self._unmet(pos) and self._coincident(pos) is None:
                return pos.copy()
        scale = self._length_scale()
        rng = np.random.default_rng(0)  # deterministic: a spec always realises the same way
        attempts = 24 if n * d <= SPARSE_REALISATION_DOF else 4
        best = None  # (scaled max error, positions)
        coincident = None  # (positions, (distance, i, j)) of a realisation with agents together
        starts: list = [] if given is None else [np.asarray(given, dtype=float).ravel()]
        first = [None, "sequential"] if n * d <= RANDOM_FIRST_DOF else ["sequential", None]
        starts += first + [None] * (attempts - 1)
        for start in starts:
            if start is None:
                pos = self._solve(rng.normal(scale=scale * np.sqrt(n), size=n * d))
            elif isinstance(start, str):
                pos = self._sequential_start(scale, np.random.default_rng(1))
                if self._scaled_max_error(pos) > 1e-12:  # polish unless exact already
                    pos = self._solve(pos.ravel())
            else:
                pos = self._solve(start)
            err = self._scaled_max_error(pos)
            if best is None or err < best[0]:
                best = (err, pos)
            if err <= REALISATION_TOL:
                pos = self._normalise(pos)
                pair = self._coincident(pos)
                if pair is None:
                    return pos
                coincident = coincident or (pos, pair)
        if coincident is not None:
            _, (dist, i, j) = coincident
            related = [_describe(c) for c in self.constraints if {i, j} <= set(members(c))]
            why = f"; {', '.join(related)} relates them" if related else ""
            raise ValueError(
                f"formation targets cannot be realised with distinct agent positions: the "
                f"realisations found put agents {i} and {j} at the same place (distance "
                f"{dist:.3g}{why}). Agents must not coincide (their bearings and angles are "
                "undefined and they collide): change the targets"
            )
        err, pos = best
        names = "; ".join(f"{_describe(c)} off by {r:.3g}" for c, r in self._unmet(pos))
        raise ValueError(
            f"formation targets cannot be realised: no configuration of {n} agents in R^{d} "
            f"attains them (best max error {err:.3g} over {len(starts)} least-squares starts). "
            f"Constraints not met: {names}"
        )

    def _sequential_start(self, scale: float, rng: np.random.Generator) -> Array:
        """Place agents one at a time, each where the constraints to agents already placed are
        met, preferring the solution farthest from the placed agents (so a triangulated shape
        is not folded onto itself). N small problems of d unknowns, each batched over its
        candidate starts.

        The next agent is the one with the most constraints whose other members are placed.
        """
        n, d = self.n_agents, self.dim
        cons = [members(c) for c in self.constraints]
        pending = np.array([len(m) for m in cons])  # unplaced members per constraint
        by_agent: list[list[int]] = [[] for _ in range(n)]
        for k, m in enumerate(cons):
            for i in m:
                by_agent[i].append(k)
        ready = np.zeros(n, dtype=np.intp)  # constraints of i whose other members are placed
        placed = np.zeros(n, dtype=bool)
        pos = np.zeros((n, d))
        directions = rng.normal(size=(16, d))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        radii = scale * np.array([0.5, 1.0, 2.0])
        for step in range(n):
            score = np.where(placed, -1, ready * (n + 1) + self.degrees)
            a = int(np.argmax(score))
            mine = [k for k in by_agent[a] if pending[k] == 1]
            if step > 0:
                partners = sorted({i for k in mine for i in cons[k] if i != a})
                if not partners:
                    partners = list(np.flatnonzero(placed))
                    mine = []
                pos[a] = self._place(pos, placed, a, mine, partners[:2], directions, radii)
            placed[a] = True
            for k in by_agent[a]:
                pending[k] -= 1
                if pending[k] == 1:
                    (last,) = (i for i in cons[k] if not placed[i])
                    ready[last] += 1
        return pos

    def _place(self, pos, placed, a, mine, partners, directions, radii) -> Array:
        """Agent ``a``'s position meeting constraints ``mine`` given the placed agents ``pos``:
        Levenberg–Marquardt from candidates around its ``partners``, then, of the solutions
        that meet them best, the one farthest from every placed agent."""
        d = self.dim
        base = pos[partners][:, None, None, :]
        cands = (base + radii[None, :, None, None] * directions[None, None]).reshape(-1, d)
        if not mine:  # nothing to meet yet: the candidate farthest from the placed agents
            others = pos[placed]
            gap = np.min(np.linalg.norm(cands[:, None] - others[None], axis=-1), axis=1)
            return cands[int(np.argmax(gap))]
        sub, agents = self._subset(mine)
        weights = sub._row_weights
        local = pos[agents]
        slot = agents.index(a)

        def residual(x: Array) -> Array:  # (B, d) → (B, rows)
            q = np.repeat(local[None], len(x), axis=0)
            q[:, slot] = x
            return sub.error_vector(q) * weights

        x = _levenberg_marquardt(residual, cands, 1e-7 * radii[1])
        err = np.max(np.abs(residual(x)), axis=1)
        good = err <= max(float(err.min()), REALISATION_TOL)
        others = pos[placed]
        gaps = np.min(np.linalg.norm(x[good][:, None] - others[None], axis=-1), axis=1)
        return x[good][int(np.argmax(gaps))]

    def _subset(self, indices: list[int]) -> tuple[Formation, list[int]]:
        """The constraints ``indices`` alone on the agents they involve (renumbered 0..k−1),
        unchecked and unrealised, in this formation's units; and those agents, in order."""
        agents = sorted({i for k in indices for i in members(self.constraints[k])})
        local = {i: j for j, i in enumerate(agents)}

        def renumber(c: Constraint) -> Constraint:
            ints = {f.name: getattr(c, f.name) for f in fields(c)}
            return replace(c, **{k: local[v] for k, v in ints.items() if isinstance(v, int)})

        sub = object.__new__(Formation)
        sub.n_agents, sub.dim = len(agents), self.dim
        sub.constraints = tuple(renumber(self.constraints[k]) for k in indices)
        sub.groups = sub._build_groups()
        sub.__dict__["_unit"] = self._unit
        return sub, agents

    @cached_property
    def _unit(self) -> float:
        """A power of two near the length scale when it is far from 1 (else 1): realisations
        are solved in these units, so tiny and huge formations converge like unit ones (exact
        in floating point)."""
        scale = self._length_scale()
        return 1.0 if 1 / 16 <= scale <= 16 else float(2.0 ** np.round(np.log2(scale)))

    @cached_property
    def _row_weights(self) -> Array:
        """1 / unit^p per row of :meth:`error_vector`, p = the length power of its type's error
        (:data:`_LENGTH_POWER`): errors in the units of :attr:`_unit`."""
        errors = self.errors(np.zeros((1, self.n_agents, self.dim)))
        return np.concatenate(
            [
                np.full(e[0].size, self._unit ** -float(_LENGTH_POWER.get(kind, 0)))
                for kind, e in errors.items()
            ]
        )

    def _scaled_max_error(self, pos: Array) -> float:
        """max |e| over the constraints at ``pos``, in the units of :attr:`_unit`."""
        return float(np.max(self.constraint_errors(pos)[0] * self._constraint_weights))

    @cached_property
    def _constraint_weights(self) -> Array:
        """1 / unit^p per constraint (p = :data:`_LENGTH_POWER` of its type)."""
        powers = [float(_LENGTH_POWER.get(c.kind, 0)) for c in self.constraints]
        return self._unit ** -np.array(powers)

    def _normalise(self, pos: Array) -> Array:
        """Centre a realisation; where every constraint is scale-free, give its sensed pairs
        unit mean length (the least-squares solution's scale is arbitrary there)."""
        pos = pos - pos.mean(axis=0)
        if all(_INVARIANCE[k][1] for k in self.groups):
            i, j = self.sensing_pairs.T
            size = np.mean(np.linalg.norm(pos[j] - pos[i], axis=1))
            if size > 0:
                pos = pos / size
        return pos

    def _unmet(self, pos: Array) -> list[tuple[Constraint, float]]:
        """Constraints not met at ``pos`` (|e| in the units of :attr:`_unit` above
        :data:`REALISATION_TOL`), worst first, with their |e|. Errors equal to the 3 significant
        digits an error message prints keep the constraints' own order, so the message does not
        depend on the least-squares solver's round-off."""
        errs = self.constraint_errors(pos)[0]
        scaled = errs * self._constraint_weights
        bad = [
            (k, c, float(r))
            for k, (c, r, w) in enumerate(zip(self.constraints, errs, scaled, strict=True))
            if not w <= REALISATION_TOL
        ]
        bad.sort(key=lambda kcr: (-float(f"{kcr[2]:.3g}"), kcr[0]))
        return [(c, r) for _, c, r in bad]

    def _coincident(self, pos: Array) -> tuple[float, int, int] | None:
        """The closest pair of agents (distance, i, j) if they coincide: closer than 1e-6 × the
        length scale (for scale-free formations, of ``pos`` itself); else None."""
        dist, i, j = closest_pair(pos)
        if any(c.length() is not None for c in self.constraints):
            scale = self._length_scale()
        else:
            a, b = self.sensing_pairs.T
            scale = float(np.mean(np.linalg.norm(pos[b] - pos[a], axis=1)))
        return (dist, i, j) if not dist > 1e-6 * scale else None

    def _length_scale(self) -> float:
        """Mean length of the targets that have one (displacement, distance; 1 if none)."""
        lengths = [x for c in self.constraints if (x := c.length()) is not None and x > 0]
        return float(np.mean(lengths)) if lengths else 1.0

    # ---------------------------------------------------------------- batched kernels
    @property
    def kinds(self) -> tuple[str, ...]:
        """The constraint types present, in the canonical order."""
        return tuple(self.groups)

    def errors(self, q: Array) -> dict[str, Array]:
        """Errors per type: ``{kind: (B, E) or (B, E, d)}`` (docs/theory.md §2 table)."""
        q = _as_batch(q)
        return {k: g.error(q) for k, g in self.groups.items()}

    def error_vector(self, q: Array) -> Array:
        """All errors stacked per formation, ``(B, rows)`` in the order of :meth:`jacobian`."""
        q = _as_batch(q)
        return np.concatenate([e.reshape(q.shape[0], -1) for e in self.errors(q).values()], axis=1)

    def constraint_errors(self, q: Array) -> Array:
        """|e| per constraint in the order of ``self.constraints``, shape ``(B, n_constraints)``."""
        q = _as_batch(q)
        out = np.empty((q.shape[0], len(self.constraints)))
        for kind, e in self.errors(q).items():
            out[:, self._order[kind]] = self.groups[kind].magnitude(e)
        return out

    @cached_property
    def _order(self) -> dict[str, Array]:
        """Positions in ``self.constraints`` of each group's rows."""
        return {
            k: np.array([i for i, c in enumerate(self.constraints) if c.kind == k], dtype=np.intp)
            for k in self.groups
        }

    def max_error(self, q: Array) -> Array:
        """max |e| over all constraints, per formation ``(B,)``."""
        q = _as_batch(q)
        return self.max_error_from(self.errors(q))

    def max_error_from(self, errors: dict[str, Array]) -> Array:
        """max |e| from per-type errors (as returned by :meth:`errors`), ``(B,)``."""
        worst = None
        for kind, e in errors.items():
            m = np.max(self.groups[kind].magnitude(e), axis=1)
            worst = m if worst is None else np.maximum(worst, m)
        return worst

    def energy(self, q: Array) -> Array:
        """Formation energy (the potential part of H^cl), ``(B,)``."""
        q = _as_batch(q)
        return sum(g.energy(q) for g in self.groups.values())

    def gradient(self, q: Array) -> Array:
        """∂(energy)/∂q = Σ_groups Jᵀ e, ``(B, N, d)``."""
        q = _as_batch(q)
        return sum(g.jacobian_transpose(q, g.error(q), self.n_agents) for g in self.groups.values())

    def jacobian_velocity(self, q: Array, qdot: Array) -> dict[str, Array]:
        """J q̇ per type (the control Jacobian of docs/theory.md §2; distance uses R^d, not 2R^d)."""
        q, qdot = _as_batch(q), _as_batch(qdot)
        return {k: g.jacobian_velocity(q, qdot) for k, g in self.groups.items()}

    def jacobian(self, q: Array) -> Array:
        """True ∂e/∂q stacked over all constraints, ``(B, rows, N·d)`` (the rigidity matrix)."""
        q = _as_batch(q)
        return np.concatenate(
            [g.true_jacobian(q, self.n_agents) for g in self.groups.values()], axis=1
        )

    # ---------------------------------------------------------------- rigidity
    @property
    def rotation_invariant(self) -> bool:
        """Every constraint is invariant to rotations of the whole formation."""
        return all(REGISTRY[k].rotation_invariant for k in self.groups)

    @property
    def scaling_invariant(self) -> bool:
        """Every constraint is invariant to uniform scaling of the whole formation."""
        return all(REGISTRY[k].scaling_invariant for k in self.groups)

    @property
    def trivial_motions(self) -> int:
        """Dimension of the motions that preserve every constraint (translations always)."""
        d = self.dim
        rotation, scaling = self.rotation_invariant, self.scaling_invariant
        return d + (d * (d - 1) // 2 if rotation else 0) + (1 if scaling else 0)

    def rigidity(self, positions: Array | None = None) -> RigidityReport:
        """Infinitesimal rigidity at ``positions`` (default: the reference realisation).

        ``rank`` is the number of singular values of ∂e/∂q above ``RANK_RTOL · max(σ_max, 1)``.
        Large formations (dN > :data:`SPARSE_RIGIDITY_DOF`) are first checked sparsely
        (:func:`_certify_rigid`, O(N + E) memory); only when that cannot certify rigidity is the
        dense O((dN)³) SVD run. The report at the reference realisation is cached.
        """
        if positions is None:
            return self._reference_rigidity
        return self._rigidity_at(np.asarray(positions, float))

    @cached_property
    def _reference_rigidity(self) -> RigidityReport:
        return self._rigidity_at(self.reference_positions)

    def _rigidity_at(self, pos: Array) -> RigidityReport:
        jac = self.jacobian(pos)[0]
        dof = self.n_agents * self.dim
        rank = None
        if dof > SPARSE_RIGIDITY_DOF:
            rank = _certify_rigid(jac, self._trivial_basis(pos), dof - self.trivial_motions)
        if rank is None:
            sv = np.linalg.svd(jac, compute_uv=False)
            rank = int(np.sum(sv > RANK_RTOL * max(sv.max(initial=0.0), 1.0)))
        required = dof - self.trivial_motions
        return RigidityReport(
            rank=rank,
            required_rank=required,
            is_rigid=rank == required,
            n_constraints=len(self.constraints),
            trivial_motions=self.trivial_motions,
            degrees_of_freedom=dof,
        )

    def _trivial_basis(self, pos: Array) -> Array:
        """Orthonormal basis ``(dN, t)`` of the motions every constraint is invariant to, at
        ``pos``: translations, rotations (if all types allow them), scaling (likewise)."""
        n, d = self.n_agents, self.dim
        c = pos - pos.mean(axis=0)
        vecs = [np.tile(np.eye(d)[k], n) for k in range(d)]
        if self.rotation_invariant:
            for a in range(d):
                for b in range(a + 1, d):
                    w = np.zeros((n, d))
                    w[:, a], w[:, b] = -c[:, b], c[:, a]
                    vecs.append(w.ravel())
        if self.scaling_invariant:
            vecs.append(c.ravel())
        basis, _ = np.linalg.qr(np.stack(vecs, axis=1))
        return basis

    def require_rigid(self, what: str = "this task") -> None:
        """Raise ``ValueError`` unless the formation is infinitesimally rigid."""
        report = self.rigidity()
        if not report.is_rigid:
            raise ValueError(
                f"{what} needs a formation with a unique shape, but it is {report}; "
                "add constraints (e.g. triangulate the graph)"
            )

    # ---------------------------------------------------------------- graph structure
    @cached_property
    def sensing_pairs(self) -> Array:
        """Unordered agent pairs any constraint relates, ``(P, 2)`` (drawing and collisions)."""
        pairs = set()
        for c in self.constraints:
            pairs.update(tuple(sorted(p)) for p in c.legs)
        return np.array(sorted(pairs), dtype=np.intp).reshape(-1, 2)

    @cached_property
    def degrees(self) -> Array:
        """Number of constraints each agent belongs to, ``(N,)``."""
        deg = np.zeros(self.n_agents, dtype=np.intp)
        for c in self.constraints:
            for i in members(c):
                deg[i] += 1
        return deg

    # ---------------------------------------------------------------- after a failure
    def without_agents(self, failed: Iterable[int]) -> Formation | None:
        """What survives when the ``failed`` agents drop out with every constraint they belong
        to: a Formation over the remaining agents, renumbered 0… in their original order
        (``[i for i in range(N) if i not in failed]``), with the matching reference positions;
        ``None`` when no constraint remains. Its :meth:`rigidity` is that of the survivors.
        """
        gone = {int(i) for i in failed}
        bad = sorted(i for i in gone if not 0 <= i < self.n_agents)
        if bad:
            raise ValueError(f"failed agents {bad} out of range 0..{self.n_agents - 1}")
        keep = [i for i in range(self.n_agents) if i not in gone]
        new = {old: k for k, old in enumerate(keep)}
        kept = [c.relabel(new) for c in self.constraints if not gone & set(c.members)]
        if not kept:
            return None
        ref = self.reference_positions[keep]
        return Formation(len(keep), self.dim, kept, reference_positions=ref)

    def __repr__(self) -> str:
        counts = ", ".join(f"{len(self._order[k])} {k}" for k in self.groups)
        return f"Formation(n_agents={self.n_agents}, dim={self.dim}, {counts})"


def _check_type(c: object) -> None:
    if not isinstance(c, ConstraintSpec):
        *rest, last = (t.__name__ for t in REGISTRY.values())
        raise TypeError(f"constraints must be {', '.join(rest)} or {last}, got {c!r}")


def _levenberg_marquardt(residual, x: Array, step: float, iterations: int = 40) -> Array:
    """Levenberg–Marquardt from every row of ``x`` (B, d) at once, for small d; ``residual``
    maps (B, d) → (B, m). The Jacobian is a central difference with ``step``."""
    b, d = x.shape
    eye = np.eye(d) * step
    lam = np.full(b, 1e-3)
    r = residual(x)
    cost = np.sum(r * r, axis=1)
    for _ in range(iterations):
        probes = np.concatenate([x[:, None] + eye, x[:, None] - eye], axis=1).reshape(-1, d)
        rp = residual(probes).reshape(b, 2, d, -1)
        jac = np.swapaxes(rp[:, 0] - rp[:, 1], 1, 2) / (2 * step)  # (B, m, d)
        jtj = np.einsum("bmi,bmj->bij", jac, jac)
        grad = np.einsum("bmi,bm->bi", jac, r)
        damp = lam[:, None, None] * (
            np.eye(d) * (np.trace(jtj, axis1=1, axis2=2)[:, None, None] + 1e-30)
        )
        trial = x - np.linalg.solve(jtj + damp, grad[..., None])[..., 0]
        rt = residual(trial)
        ct = np.sum(rt * rt, axis=1)
        better = ct < cost
        x = np.where(better[:, None], trial, x)
        r = np.where(better[:, None], rt, r)
        cost = np.where(better, ct, cost)
        lam = np.where(better, lam / 3, lam * 4)
        if np.all(cost < 1e-30):
            break
    return x


def _check_indices(c: Constraint, n: int) -> None:
    m = members(c)
    for i in m:
        if not isinstance(i, int | np.integer) or not 0 <= i < n:
            raise ValueError(f"{_describe(c)}: agent index {i!r} out of range 0..{n - 1}")
    if len(set(m)) != len(m):
        raise ValueError(f"{_describe(c)}: a constraint must relate distinct agents")


def _certify_rigid(jac: Array, trivial: Array, required: int) -> int | None:
    """``required`` if the rigidity matrix ``jac`` (rows, dN) provably has that rank, else None.

    ``trivial`` (dN, t) spans motions in the null space of ``jac``. Deleting t columns C on which
    ``trivial`` is invertible (pivoted QR) keeps the rank (every null vector is a trivial motion
    plus one vanishing on C), so rank = dN − t iff J' = jac[:, ¬C] has full column rank. By
    interlacing σ_min(J') ≤ σ_{dN−t}(jac), so σ_min(J') above the rank threshold (with a
    margin) means rank = dN − t. σ_min(J')² is the smallest eigenvalue of the sparse J'ᵀJ'
    (shift-invert Lanczos on a sparse LU): an estimate, not a proof, which is why anything short
    of a clear margin goes to the dense SVD.
    """
    import scipy.linalg
    import scipy.sparse as sp
    from scipy.sparse.linalg import eigsh

    dof, t = trivial.shape
    if required != dof - t or required <= 0:
        return None
    scale = max(float(np.max(np.abs(jac), initial=0.0)), 1e-300)
    if np.max(np.abs(jac @ trivial)) > 1e-9 * scale * np.sqrt(dof):
        return None  # the trivial motions are not (numerically) in the null space
    _, _, piv = scipy.linalg.qr(trivial.T, pivoting=True, mode="economic")
    keep = np.setdiff1d(np.arange(dof), piv[:t])
    js = sp.csc_matrix(jac)
    norm_sq = float(sp.linalg.norm(js.T @ js, 1))  # ≥ σ_max(jac)²: a conservative threshold
    jp = js[:, keep]
    gram = (jp.T @ jp).tocsc()
    try:
        lam = float(eigsh(gram, k=1, sigma=0.0, which="LM", return_eigenvectors=False)[0])
    except (RuntimeError, ValueError, np.linalg.LinAlgError):
        return None  # singular (not rigid) or ill-posed: let the dense SVD decide
    tol = RANK_RTOL * max(np.sqrt(norm_sq), 1.0)
    # a margin of 10 on σ (100 on λ) over the dense test's threshold; tests/test_vector.py checks
    # this path against the dense SVD
    if lam > 0 and np.sqrt(lam) > 10.0 * tol:
        return required
    return None


def closest_pair(pos: Array) -> tuple[float, int, int]:
    """The smallest distance between two agents of ``pos`` (N, d) and their indices (i < j).

    O(N log N) with a k-d tree for large N (same value and pair as the all-pairs search)."""
    pos = np.asarray(pos, dtype=float)
    if len(pos) > 64 and np.all(np.isfinite(pos)):
        from scipy.spatial import cKDTree

        tree = cKDTree(pos)
        near, _ = tree.query(pos, k=2)
        cand = np.array(sorted(tree.query_pairs(float(np.min(near[:, 1])) * (1 + 1e-9) + 1e-300)))
        if len(cand):
            i, j = cand[:, 0], cand[:, 1]  # i < j, sorted row-major like the dense argmin
            diff = pos[i] - pos[j]
            dist = np.sqrt(np.sum(diff**2, axis=-1))
            k = int(np.argmin(dist))
            return float(dist[k]), int(i[k]), int(j[k])
    diff = pos[:, None, :] - pos[None, :, :]
    dist = np.sqrt(np.sum(diff**2, axis=-1))
    np.fill_diagonal(dist, np.inf)
    i, j = np.unravel_index(np.argmin(dist), dist.shape)
    return float(dist[i, j]), int(min(i, j)), int(max(i, j))

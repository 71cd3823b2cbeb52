"""Batch-first simulator: B formations of N agents stepped together, no per-agent loops.

The world owns the physics and the formation quantities; environments own the API. Arrays are
``(B, N, d)``; the single environments use B = 1.

Cost per step is O(B·(N + E)) (``min_distance``: O(B·N log N)): edge quantities are
gathered once (``np.take`` on index arrays) and shared by H^cl, the errors, the distances and
the observations of the same state (a cache dropped whenever the state or the parameters are
set). Reading ``q``, ``qdot``, ``masses``, ``friction`` or ``target_velocity`` has no side
effect: they are read-only views; write with :meth:`FormationSim.set_state`,
:meth:`FormationSim.set_plant` or by assigning a whole array.

The fused pass (:meth:`FormationSim.measure`) computes every info quantity and the observations
of a state in one pass over the edges; from :data:`THREAD_MIN_COPIES` copies on it splits the
batch into contiguous slices, one per thread (numpy releases the GIL inside its kernels). Every
quantity is computed row by row, so the threaded result equals the single-threaded one bit for
bit (``tests/test_core.py``).

``backend="numba"`` (or ``"auto"`` with numba installed; :func:`resolve_backend`) runs the same
pass as one compiled kernel (:mod:`formation_envs.kernels_numba`, ``prange`` over the copies);
the numpy code here stays the reference, and the kernel gives the same numbers bit for bit
(``tests/test_kernels_numba.py``). numba is imported only when that backend is chosen.
"""

from __future__ import annotations

import importlib.util
import os
from concurrent.futures import ThreadPoolExecutor
from functools import cache, partial

import numpy as np
from scipy.spatial import cKDTree

from formation_envs.constraints import EdgeGroup, einsum, gather
from formation_envs.dynamics import ZOHCoefficients, closed_loop_hamiltonian, zoh_apply
from formation_envs.errors import ConfigError, did_you_mean
from formation_envs.formation import Formation
from formation_envs.observation import ObservationBuilder

Array = np.ndarray

#: Up to this many agents ``min_distance`` checks all N(N−1)/2 pairs directly; above, exact
#: O(N log N) searches: a k-d tree per copy (N ≥ KDTREE_MIN_AGENTS, or few copies), else a
#: sort-and-sweep along x vectorised over the copies.
ALL_PAIRS_MAX = 32
KDTREE_MIN_AGENTS = 128
#: Observations of large batches are built this many bytes (of float64 rows) at a time.
OBS_CHUNK_BYTES = 1 << 19

#: From this many copies on the fused pass runs on several threads. Measured on the shared
#: 2-core machine of docs/benchmark.md: the handoff costs CPU time (+1 % to +35 %) and the second
#: core is rarely free there: up to 8192 copies the threaded pass never ran faster (0.6-1.07x of
#: one thread), so only larger batches are split; lower it on a machine with idle cores.
THREAD_MIN_COPIES = 16384
#: From this many entries on :func:`all_finite` checks a sum first (one pass, no bool array).
SUM_CHECK_MIN = 1 << 14
#: Environment variable overriding the default thread count (the cores this process may use).
THREADS_ENV = "FORMATION_ENVS_THREADS"
#: Environment variable overriding the default backend (:data:`BACKENDS`).
BACKEND_ENV = "FORMATION_ENVS_BACKEND"
#: The fused pass's implementations: ``"numpy"`` (the reference), ``"numba"`` (the compiled
#: kernel, ``pip install 'formation-envs[fast]'``) and ``"auto"`` (numba when it is installed
#: and implements every constraint type of the formation, else numpy).
BACKENDS: tuple[str, ...] = ("auto", "numpy", "numba")
#: The info quantities of the fused pass, in the order of ``engine.INFO_KEYS``.
MEASURED_KEYS: tuple[str, ...] = (
    "hamiltonian",
    "formation_error",
    "velocity_error",
    "min_distance",
    "min_constraint_distance",
)

#: ``x.all()`` over the whole array, without the method's Python-level dispatch.
_all = partial(np.logical_and.reduce, axis=None)
_sum_all = partial(np.add.reduce, axis=None)


def all_finite(x: Array) -> bool:
    """Whether every entry of ``x`` is finite. Large arrays: one summing pass in the usual case
    (a NaN or ±inf entry makes the sum non-finite), the exact test only when the sum is not
    finite (which an overflowing sum of finite entries can also cause)."""
    if x.size < SUM_CHECK_MIN:  # small: the exact test is cheaper than np.errstate
        return bool(_all(np.isfinite(x)))
    with np.errstate(over="ignore", invalid="ignore"):
        if np.isfinite(_sum_all(x)):
            return True
    return bool(_all(np.isfinite(x)))


def default_threads() -> int:
    """Threads of the fused pass: ``$FORMATION_ENVS_THREADS`` if set, else the number of cores
    this process may run on (``os.sched_getaffinity``)."""
    value = os.environ.get(THREADS_ENV)
    if value is not None:
        try:
            return check_threads(int(value), THREADS_ENV)
        except ValueError:
            raise ConfigError(f"{THREADS_ENV} must be a positive integer, got {value!r}") from None
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - platforms without sched_getaffinity
        return max(1, os.cpu_count() or 1)


@cache
def numba_available() -> bool:
    """Whether numba is installed (without importing it)."""
    return importlib.util.find_spec("numba") is not None


def numba_chosen() -> bool:
    """Whether the optional numba kernels outside the simulator (the baseline's force, the
    training normaliser) run: numba installed and ``$FORMATION_ENVS_BACKEND`` not ``numpy``."""
    return os.environ.get(BACKEND_ENV, "auto") != "numpy" and numba_available()


def resolve_backend(backend: str | None, formation: Formation) -> str:
    """The backend ``"numpy"`` or ``"numba"`` that runs the fused pass of ``formation``.

    ``backend``: one of :data:`BACKENDS`, or None for ``$FORMATION_ENVS_BACKEND`` (default
    ``"auto"``). ``"numba"`` without numba installed, or for a formation with a constraint type
    the kernels do not implement, is a :class:`~formation_envs.errors.ConfigError`."""
    what = "backend"
    if backend is None:
        backend, what = os.environ.get(BACKEND_ENV, "auto"), BACKEND_ENV
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise ConfigError(
            f"{what} must be one of {list(BACKENDS)}, got {backend!r}"
            f"{did_you_mean(backend, BACKENDS)}"
        )
    if backend == "numpy":
        return backend
    if not numba_available():
        if backend == "auto":
            return "numpy"
        raise ConfigError(
            f"{what}='numba' needs numba, which is not installed: "
            "pip install 'formation-envs[fast]' (or choose backend='numpy')"
        )
    missing = [k for k in formation.groups if k not in NUMBA_KINDS]
    if missing:
        if backend == "auto":
            return "numpy"
        raise ConfigError(
            f"{what}='numba' has no kernel for the constraint types {missing} of this "
            f"formation (it implements {sorted(NUMBA_KINDS)}); choose backend='numpy'"
        )
    return "numba"


#: The constraint types :mod:`formation_envs.kernels_numba` implements (kept here so that
#: choosing a backend imports no numba).
NUMBA_KINDS = frozenset({"displacement", "distance", "bearing", "angle", "signed_area"})


def check_threads(threads: object, name: str = "threads") -> int:
    """``threads`` as a validated thread count (a positive integer)."""
    if isinstance(threads, bool) or not isinstance(threads, int | np.integer) or threads < 1:
        raise ConfigError(f"{name} must be a positive integer, got {threads!r}")
    return int(threads)


_POOLS: dict[int, ThreadPoolExecutor] = {}


def _pool(workers: int) -> ThreadPoolExecutor:
    """A process-wide pool of ``workers`` threads (shared by every simulator)."""
    pool = _POOLS.get(workers)
    if pool is None:
        pool = _POOLS[workers] = ThreadPoolExecutor(workers, thread_name_prefix="formation")
    return pool


def batch_slices(bsz: int, parts: int) -> list[slice]:
    """``parts`` contiguous slices of ``range(bsz)``, sizes differing by at most one."""
    bounds = np.linspace(0, bsz, parts + 1).round().astype(int).tolist()
    return [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


def _sq_norm(x: Array) -> Array:
    return einsum("bpi,bpi->bp", x, x)


def row_min(x: Array) -> Array:
    """``x.min(axis=1)`` for (B, K); with many short rows column by column (numpy's reduction
    over a short inner axis costs ~10 ns per element; this is exact, min has no rounding)."""
    bsz, k = x.shape
    if bsz < 64 or k > 16:
        return np.minimum.reduce(x, axis=1)  # = x.min(axis=1), without the method's wrapper
    out = x[:, 0].copy()
    for j in range(1, k):  # K ≤ 16 columns, each vectorised over the batch
        np.minimum(out, x[:, j], out=out)
    return out


def row_max(x: Array) -> Array:
    """``x.max(axis=1)`` for (B, K); see :func:`row_min`."""
    bsz, k = x.shape
    if bsz < 64 or k > 16:
        return np.maximum.reduce(x, axis=1)
    out = x[:, 0].copy()
    for j in range(1, k):
        np.maximum(out, x[:, j], out=out)
    return out


def _read_only(x: Array) -> Array:
    view = x.view()
    view.flags.writeable = False
    return view


class _lazy:
    """A per-instance cached attribute (``functools.cached_property`` without its lock, which
    costs microseconds per first access in Python 3.11: this runs several times per step)."""

    def __init__(self, fn) -> None:
        self.fn, self.name = fn, fn.__name__
        self.__doc__ = fn.__doc__

    def __get__(self, obj, cls=None):
        if obj is None:
            return self
        value = obj.__dict__[self.name] = self.fn(obj)
        return value


class _Measured:
    """Quantities of one state (q, q̇), each computed at most once (see the module docstring)."""

    def __init__(self, sim: FormationSim, rows: slice | None = None) -> None:
        self.sim = sim
        self.obs: Array | None = None  # observations of the fused pass, not yet handed over
        self.obs_built: Array | None = None  # the last observations the fused pass built
        self.obs_finite = True  # whether all of obs_built is finite
        self.info_values: dict[str, Array] | None = None  # infos() once the pass has run
        if rows is None:  # the whole batch
            self.q, self.qdot = sim._q, sim._qdot
            self.masses, self.target_velocity = sim._masses, sim._target_velocity
        else:
            self.q, self.qdot = sim._q[rows], sim._qdot[rows]
            self.masses, self.target_velocity = sim._masses[rows], sim._target_velocity[rows]

    @_lazy
    def xi(self) -> Array:
        """ξ = q̇ − v*, (B, N, d)."""
        return self.qdot - self.target_velocity[:, None, :]

    @_lazy
    def xi_sq(self) -> Array:
        return _sq_norm(self.xi)

    @_lazy
    def edge_vectors(self) -> dict[str, tuple[Array, Array | None]]:
        """Per edge group: z (B, E, d) and |z|² (distance groups; else None)."""
        out = {}
        for kind, g in self.sim._edge_groups:
            z = g.edge_vectors(self.q)
            out[kind] = (z, _sq_norm(z) if kind == "distance" else None)
        return out

    @_lazy
    def errors(self) -> dict[str, Array]:
        """e per group, in ``formation.groups`` order (as ``Formation.errors``)."""
        out = {}
        edges = self.edge_vectors
        for kind, g in self.sim.formation.groups.items():
            if isinstance(g, EdgeGroup):
                out[kind] = g.error_from(*edges[kind])
            else:
                out[kind] = g.error(self.q)
        return out

    @_lazy
    def constraint_errors(self) -> Array:
        """|e| per constraint, (B, C) (``Formation.constraint_errors``), read-only: shared by
        every caller of this state."""
        out = self.sim.formation.constraint_errors(self.q)
        out.flags.writeable = False
        return out

    @_lazy
    def energy(self) -> Array:
        groups, total = self.sim.formation.groups, None
        for k, e in self.errors.items():  # no sum(): its 0 + array is one more pass
            part = groups[k].energy_from(e)
            total = part if total is None else total + part
        return total

    @_lazy
    def hamiltonian(self) -> Array:
        return closed_loop_hamiltonian(self.masses, self.xi_sq, self.energy)

    @_lazy
    def formation_error(self) -> Array:
        """max |e| over all constraints, (B,)."""
        groups, worst = self.sim.formation.groups, None
        for kind, e in self.errors.items():
            m = row_max(groups[kind].magnitude(e))
            worst = m if worst is None else np.maximum(worst, m)
        return worst

    @_lazy
    def distances(self) -> tuple[Array, Array, Array]:
        """max_i |ξ_i|, the smallest distance between any two agents and between two agents
        sharing a constraint, each (B,)."""
        return np.sqrt(row_max(self.xi_sq)), np.sqrt(self.min_sq), np.sqrt(self.min_constraint_sq)

    def infos(self) -> dict[str, Array]:
        """Every quantity of :data:`MEASURED_KEYS`, (B,) each."""
        velocity, distance, constraint = self.distances
        return {
            "hamiltonian": self.hamiltonian,
            "formation_error": self.formation_error,
            "velocity_error": velocity,
            "min_distance": distance,
            "min_constraint_distance": constraint,
        }

    def observations(self, dtype: np.dtype, out: Array | None = None) -> tuple[Array, bool]:
        """The observations (B, N, size), into ``out`` if given, and whether all are finite.
        Large batches are built in cache-sized chunks of copies (the temporaries stay in
        cache; the same numbers), each checked while it is in cache."""
        sim = self.sim
        errors = [self.errors[kind] for kind, _ in sim._edge_groups]
        build = sim.obs_builder.build_from_errors
        q, qdot, xi = self.q, self.qdot, self.xi
        bsz, n = q.shape[:2]
        size = sim.obs_builder.layout.size
        chunk = max(16, OBS_CHUNK_BYTES // (n * size * 8))
        if bsz <= chunk:
            out = build(q, qdot, xi, errors, dtype, out=out)
            return out, all_finite(out)
        if out is None:
            out = np.empty((bsz, n, size), dtype)
        finite = True
        for s in range(0, bsz, chunk):
            sl = slice(s, s + chunk)
            build(q[sl], qdot[sl], xi[sl], [e[sl] for e in errors], dtype, out=out[sl])
            finite = all_finite(out[sl]) and finite  # checked while the chunk is in cache
        return out, finite

    @_lazy
    def min_constraint_sq(self) -> Array:
        sim = self.sim
        if sim._pairs_are_edges:
            best = None
            for z, z2 in self.edge_vectors.values():
                m = row_min(_sq_norm(z) if z2 is None else z2)
                best = m if best is None else np.minimum(best, m)
            return best
        i, j = sim._pairs
        return row_min(_sq_norm(gather(self.q, j) - gather(self.q, i)))

    @_lazy
    def min_sq(self) -> Array:
        sim = self.sim
        if sim._other_pairs is None:
            q = self.q
            n, bsz = q.shape[1], q.shape[0]
            if (n >= KDTREE_MIN_AGENTS or bsz <= 4) and np.isfinite(q).all():
                return _kdtree_min_sq(q, self.min_constraint_sq)
            return _sweep_min_sq(q, self.min_constraint_sq)
        i, j = sim._other_pairs
        if len(i) == 0:
            return self.min_constraint_sq
        return np.minimum(
            self.min_constraint_sq, row_min(_sq_norm(gather(self.q, j) - gather(self.q, i)))
        )


def _kdtree_min_sq(q: Array, bound: Array) -> Array:
    """Exact min over all pairs of |q_j − q_i|², (B,), with a k-d tree per copy.

    ``bound`` (B,) is a pair's squared distance (the closest constraint pair): only pairs within
    √bound can beat it, and the tree lists those (``query_pairs``, O(N log N)); their squared
    distances are then computed as everywhere else, so the result is the all-pairs minimum.
    """
    out = bound.copy()
    for b in range(q.shape[0]):  # a loop over copies, each O(N log N) in C
        radius = float(np.sqrt(bound[b])) * (1.0 + 1e-9)
        tree = cKDTree(q[b], balanced_tree=False, compact_nodes=False)
        pairs = tree.query_pairs(radius, output_type="ndarray")
        if len(pairs):
            diff = q[b, pairs[:, 1]] - q[b, pairs[:, 0]]
            out[b] = min(out[b], float(np.min(np.einsum("pi,pi->p", diff, diff))))
    return out


def _sweep_min_sq(q: Array, bound: Array) -> Array:
    """Exact min over all pairs of |q_j − q_i|², (B,), by sorting along x per copy.

    With agents sorted by x, pairs k apart in the order only need checking while some
    Δx² < the best squared distance so far (``bound``, e.g. the closest constraint pair):
    the x-gap only grows with k. O(B·N·(log N + K)) with K the number of x-neighbours
    closer than the minimum distance (small for spread-out formations).
    """
    order = np.argsort(q[..., 0], axis=1, kind="stable")
    qs = np.take_along_axis(q, order[..., None], axis=1)
    xs = qs[..., 0]
    best = bound.copy()
    n = q.shape[1]
    for k in range(1, n):  # loop over order offsets, each vectorised over copies and agents
        gap = xs[:, k:] - xs[:, :-k]
        if not np.any(gap * gap < best[:, None]):
            break
        best = np.minimum(best, np.min(_sq_norm(qs[:, k:] - qs[:, :-k]), axis=1))
    return best


class FormationSim:
    """State (q, q̇) of B copies of one formation, with exact ZOH steps.

    Args:
        formation: the constraint set (shared by all copies).
        masses, friction: plant parameters m_i, D^r_i, each ``(B, N)``.
        target_velocity: v*, ``(B, d)``.
        dt: control period in seconds.
        threads: threads of the fused pass (:meth:`measure`): the numpy backend's from
            :data:`THREAD_MIN_COPIES` copies on, the numba kernel's from
            ``kernels_numba.PARALLEL_MIN_COPIES``; default :func:`default_threads`. The
            results do not depend on it.
        backend: ``"numpy"``, ``"numba"`` or ``"auto"`` (:func:`resolve_backend`; default
            ``$FORMATION_ENVS_BACKEND``, else ``"auto"``). The results do not depend on it.
    """

    def __init__(
        self,
        formation: Formation,
        masses: Array,
        friction: Array,
        target_velocity: Array,
        dt: float,
        threads: int | None = None,
        backend: str | None = None,
    ) -> None:
        self.formation = formation
        self.threads = default_threads() if threads is None else check_threads(threads)
        self.backend = resolve_backend(backend, formation)
        # C-contiguous float64 (the numba kernel reads them as they are)
        self._masses = np.ascontiguousarray(masses, dtype=float)
        self._friction = np.ascontiguousarray(friction, dtype=float)
        self._target_velocity = np.ascontiguousarray(target_velocity, dtype=float)
        self.dt = float(dt)
        self.obs_builder = ObservationBuilder(formation)
        bsz, n, d = self._masses.shape[0], formation.n_agents, formation.dim
        self._q = np.zeros((bsz, n, d))
        self._qdot = np.zeros((bsz, n, d))
        self._memo: _Measured | None = None
        self._zoh: ZOHCoefficients | None = None
        self._zoh_tables: tuple[Array, ...] | None = None  # the numba ZOH kernel's (B, N)
        self._step_finite: bool | None = None  # the numba step's finiteness, until a write
        pairs = formation.sensing_pairs
        self._pairs = (pairs[:, 0], pairs[:, 1])
        # small N: min_distance = min(constraint pairs, the other pairs), both gathered
        self._other_pairs = None
        if n <= ALL_PAIRS_MAX:
            sensed = {tuple(p) for p in pairs.tolist()}
            other = [
                p
                for p in zip(*np.triu_indices(n, 1), strict=True)
                if tuple(map(int, p)) not in sensed
            ]
            self._other_pairs = (
                tuple(np.array(c, dtype=np.intp).reshape(-1) for c in zip(*other, strict=True))
                if other
                else (np.zeros(0, np.intp), np.zeros(0, np.intp))
            )
        self._edge_groups = [
            (k, g) for k, g in formation.groups.items() if isinstance(g, EdgeGroup)
        ]
        edge_pairs = {
            tuple(sorted(p))
            for _, g in self._edge_groups
            for p in zip(g.tail.tolist(), g.head.tolist(), strict=True)
        }
        self._pairs_are_edges = edge_pairs == {tuple(p) for p in pairs.tolist()}
        self._kernel = None  # the numba kernel's plan (kernels_numba.Plan), backend "numba"
        if self.backend == "numba":
            from formation_envs import kernels_numba  # imports numba: only on this backend

            self._kernels = kernels_numba
            self._kernel = kernels_numba.Plan.build(formation, self.obs_builder)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.pop("_kernels", None)  # a module: re-imported on unpickling
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if self._kernel is not None:
            from formation_envs import kernels_numba

            self._kernels = kernels_numba

    # -------------------------------------------------------------- state (read-only views)
    @property
    def q(self) -> Array:
        """Positions (B, N, d), a read-only view (write with :meth:`set_state`)."""
        return _read_only(self._q)

    @q.setter
    def q(self, value: Array) -> None:
        self._memo = self._step_finite = None
        self._q = np.array(value, dtype=float, order="C")

    @property
    def qdot(self) -> Array:
        """Velocities (B, N, d), a read-only view (write with :meth:`set_state`)."""
        return _read_only(self._qdot)

    @qdot.setter
    def qdot(self, value: Array) -> None:
        self._memo = self._step_finite = None
        self._qdot = np.array(value, dtype=float, order="C")

    @property
    def masses(self) -> Array:
        """m_i, (B, N), a read-only view (write with :meth:`set_plant`)."""
        return _read_only(self._masses)

    @masses.setter
    def masses(self, value: Array) -> None:
        self._memo = self._zoh = self._step_finite = None
        self._masses = np.array(value, dtype=float, order="C")

    @property
    def friction(self) -> Array:
        """D^r_i, (B, N), a read-only view (write with :meth:`set_plant`)."""
        return _read_only(self._friction)

    @friction.setter
    def friction(self, value: Array) -> None:
        self._memo = self._zoh = self._step_finite = None
        self._friction = np.array(value, dtype=float, order="C")

    @property
    def target_velocity(self) -> Array:
        """v*, (B, d), a read-only view."""
        return _read_only(self._target_velocity)

    @target_velocity.setter
    def target_velocity(self, value: Array) -> None:
        self._memo = self._step_finite = None
        self._target_velocity = np.array(value, dtype=float, order="C")

    @property
    def num_envs(self) -> int:
        return self._q.shape[0]

    def set_state(self, q: Array, qdot: Array, index: Array | slice | int = slice(None)) -> None:
        """Write q and q̇ of copies ``index`` (drops the step cache)."""
        self._memo = self._step_finite = None
        self._q[index] = q
        self._qdot[index] = qdot

    def set_plant(
        self,
        index: Array | slice | int,
        masses: Array | None = None,
        friction: Array | None = None,
    ) -> None:
        """Write the plant's m_i and/or D^r_i of copies ``index`` (drops the cached ZOH step)."""
        self._memo = self._zoh = self._step_finite = None
        if masses is not None:
            self._masses[index] = masses
        if friction is not None:
            self._friction[index] = friction

    def step(self, force: Array) -> None:
        """Hold ``force`` (B, N, d) for one control period (numba backend: its ZOH kernel,
        the same numbers, which also tells :meth:`all_finite`)."""
        if self._zoh is None:
            self._zoh = ZOHCoefficients.from_params(self._masses, self._friction, self.dt)
            self._zoh_tables = None
        self._memo = None
        if self._kernel is None:
            self._q, self._qdot = zoh_apply(self._q, self._qdot, force, self._zoh)
            return
        if self._zoh_tables is None:  # (B, N) each: e^{−a dt}, φ₁, φ₂, m (1 when masses is None)
            z, shape = self._zoh, self._masses.shape
            parts = (z.decay, z.phi1, z.phi2, 1.0 if z.masses is None else z.masses)
            self._zoh_tables = tuple(
                np.ascontiguousarray(np.broadcast_to(np.reshape(x, np.shape(x)[:2]), shape))
                for x in parts
            )
        q, qdot = np.empty_like(self._q), np.empty_like(self._qdot)
        force = np.ascontiguousarray(force, dtype=float)
        unit = self._zoh.masses is None
        finite = self._kernels.zoh_step(
            self._q, self._qdot, force, *self._zoh_tables, unit, q, qdot
        )
        self._q, self._qdot, self._step_finite = q, qdot, finite

    @property
    def _m(self) -> _Measured:
        if self._memo is None:
            self._memo = _Measured(self)
        return self._memo

    # -------------------------------------------------------------- measured quantities
    def measure(self, obs_dtype: np.dtype | type | None = np.float32) -> None:
        """Run the fused pass: every quantity of :data:`MEASURED_KEYS` and, unless
        ``obs_dtype`` is None, the observations in that dtype, from one pass over the edges;
        threaded over slices of the copies from :data:`THREAD_MIN_COPIES` on. The results are
        kept for this state: :meth:`infos`, :meth:`hamiltonian` … return them, and the next
        :meth:`observations` call of that dtype takes the observations."""
        m = self._m
        want_obs = obs_dtype is not None and (m.obs is None or m.obs.dtype != obs_dtype)
        bsz = self.num_envs
        if self._kernel is not None:
            self._measure_numba(m, obs_dtype if want_obs else None)
            return
        if bsz < THREAD_MIN_COPIES or self.threads == 1:
            if want_obs:
                m.obs, m.obs_finite = m.observations(obs_dtype)
                m.obs_built = m.obs
            if m.info_values is None:
                m.info_values = m.infos()
            return
        if m.info_values is not None and not want_obs:
            return
        obs = None
        if want_obs:
            obs = np.empty((bsz, self.formation.n_agents, self.obs_builder.layout.size), obs_dtype)
        parts = batch_slices(bsz, self.threads)
        errstate = np.geterr()  # numpy's error state is per thread: the workers take the caller's

        def work(rows: slice) -> tuple[dict[str, Array], bool]:
            with np.errstate(**errstate):
                part = _Measured(self, rows)
                finite = True if obs is None else part.observations(obs.dtype, obs[rows])[1]
                return part.infos(), finite

        pool = _pool(len(parts) - 1)  # the caller's thread takes the first slice
        futures = [pool.submit(work, rows) for rows in parts[1:]]
        results = [work(parts[0])] + [f.result() for f in futures]
        if m.info_values is None:
            whole = {k: np.concatenate([r[0][k] for r in results]) for k in MEASURED_KEYS}
            m.__dict__["hamiltonian"] = whole["hamiltonian"]
            m.__dict__["formation_error"] = whole["formation_error"]
            m.__dict__["distances"] = tuple(whole[k] for k in MEASURED_KEYS[2:])
            m.info_values = whole
        if obs is not None:
            m.obs = m.obs_built = obs
            m.obs_finite = all(r[1] for r in results)

    def _measure_numba(self, m: _Measured, obs_dtype: np.dtype | type | None) -> None:
        """:meth:`measure` by the numba kernel (the same numbers)."""
        if m.info_values is not None and obs_dtype is None:
            return
        infos, cerr, obs, finite = self._kernels.measure(
            self._kernel, self._q, self._qdot, self._masses, self._target_velocity, obs_dtype,
            self.threads,
        )  # fmt: skip
        if m.info_values is None:
            h, f, v, d, c = infos
            memo = m.__dict__
            memo["hamiltonian"], memo["formation_error"], memo["distances"] = h, f, (v, d, c)
            cerr.flags.writeable = False  # shared by every caller of this state
            memo["constraint_errors"] = cerr
            m.info_values = {
                "hamiltonian": h,
                "formation_error": f,
                "velocity_error": v,
                "min_distance": d,
                "min_constraint_distance": c,
            }
        if obs is not None:
            m.obs = m.obs_built = obs
            m.obs_finite = bool(_all(finite))

    def _measured(self) -> _Measured:
        """This state's quantities; with the numba backend, after its fused pass."""
        m = self._m
        if self._kernel is not None and m.info_values is None:
            self._measure_numba(m, None)
        return m

    def infos(self) -> dict[str, Array]:
        """Every quantity of :data:`MEASURED_KEYS`, each ``(B,)``, in a new dict (from the
        fused pass, run without observations if it has not run for this state)."""
        m = self._m
        if m.info_values is None:
            self.measure(None)
        return dict(m.info_values)

    def hamiltonian(self) -> Array:
        """H^cl = Σ_i |p_i − m_i v*|²/(2 m_i) + formation energy, ``(B,)`` (docs/theory.md §3;
        :func:`~formation_envs.dynamics.closed_loop_hamiltonian`)."""
        return self._measured().hamiltonian

    def formation_error(self) -> Array:
        """max |e| over all constraints, ``(B,)``."""
        return self._measured().formation_error

    def velocity_error(self) -> Array:
        """max_i |q̇_i − v*|, ``(B,)``."""
        return self._measured().distances[0]

    def min_distance(self) -> Array:
        """Smallest distance between any two agents, ``(B,)`` (exact for every N)."""
        return self._measured().distances[1]

    def constraint_errors(self) -> Array:
        """|e| per constraint in ``formation.constraints`` order, ``(B, C)``, read-only; computed
        once per state (the failure-aware infos and the per-agent cost shares both use it; with
        the numba backend by its fused pass, the same numbers)."""
        return self._measured().constraint_errors

    def min_constraint_distance(self) -> Array:
        """Smallest distance between two agents sharing a constraint, ``(B,)``: where bearings
        and angles become undefined (the termination test)."""
        return self._measured().distances[2]

    def all_finite(self) -> bool:
        """Whether q and q̇ of every copy are finite (one pass each; free after a numba step)."""
        if self._step_finite is not None:
            return self._step_finite
        return bool(_all(np.isfinite(self._q)) and _all(np.isfinite(self._qdot)))

    def is_finite(self) -> Array:
        """(B,) bool: copies whose q and q̇ are finite."""
        q, qdot = self._q, self._qdot
        if self.all_finite():  # the usual case
            return np.ones(q.shape[0], dtype=bool)
        return np.all(np.isfinite(q), axis=(1, 2)) & np.all(np.isfinite(qdot), axis=(1, 2))

    def observations(
        self, dtype: np.dtype | type = np.float64, index: Array | None = None
    ) -> Array:
        """Local observations of every agent, ``(B, N, obs_size)`` (``dtype``, default float64);
        with ``index``, only those copies' (the same numbers as their rows of the full batch)."""
        if index is not None:
            q, qdot = self._q[index], self._qdot[index]
            return self.obs_builder.build(q, qdot, self._target_velocity[index], dtype=dtype)
        m = self._m
        if m.obs is None or m.obs.dtype != dtype:
            self.measure(dtype)
        obs, m.obs = m.obs, None  # handed over once: the caller may write into it
        return obs

    def observations_finite(self, obs: Array) -> bool:
        """Whether every entry of ``obs`` is finite; free for the array the last fused pass
        built (it checked each chunk while building it)."""
        m = self._memo
        if m is not None and m.obs_built is obs:
            return m.obs_finite
        return all_finite(obs)

    def global_state(self) -> Array:
        """[q − centroid, q̇ − v*] flattened per copy, ``(B, 2·N·d)``."""
        q = self._q
        centred = q - q.mean(axis=1, keepdims=True)
        xi = self._qdot - self._target_velocity[:, None, :]
        return np.concatenate(
            [centred.reshape(self.num_envs, -1), xi.reshape(self.num_envs, -1)], 1
        )

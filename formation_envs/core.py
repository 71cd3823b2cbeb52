"""Batch-first simulator: B formations of N agents stepped together, no per-agent loops.

The world owns the physics and the formation quantities; environments own the API. Arrays are
``(B, N, d)``; the single environments use B = 1.

Every info quantity of :data:`MEASURED_KEYS`, the |e| per constraint and the observations of a
state come from one compiled pass over the copies (:meth:`FormationSim.measure`,
:mod:`formation_envs.kernels_numba`; ``prange`` over the copies for large batches), kept until
the state or the plant is written. The plant step is the exact zero-order hold, also compiled.
Reading ``q``, ``qdot``, ``masses``, ``friction`` or ``target_velocity`` has no side effect:
they are read-only views; write with :meth:`FormationSim.set_state`,
:meth:`FormationSim.set_plant` or by assigning a whole array.
"""

from __future__ import annotations

import numba
import numpy as np

from formation_envs import kernels_numba
from formation_envs.dynamics import ZOHCoefficients
from formation_envs.errors import ConfigError
from formation_envs.formation import Formation
from formation_envs.observation import ObservationBuilder

Array = np.ndarray

#: From this many entries on :func:`all_finite` checks a sum first (one pass, no bool array).
SUM_CHECK_MIN = 1 << 14
#: The info quantities of the fused pass (``engine.INFO_KEYS`` but the control effort; the
#: closest pair's indices are those of :func:`~formation_envs.proximity.closest_pairs` up to
#: ``kernels_numba.ALL_PAIRS_MAX`` agents, else ``kernels_numba.NOT_PAIRED``).
MEASURED_KEYS: tuple[str, ...] = (
    "hamiltonian",
    "formation_error",
    "velocity_error",
    "min_distance",
    "min_constraint_distance",
    "closest_i",
    "closest_j",
)

_all = np.logical_and.reduce  # x.all(axis=None), without the method's Python-level dispatch


def all_finite(x: Array) -> bool:
    """Whether every entry of ``x`` is finite. Large arrays: one summing pass in the usual case
    (a NaN or ±inf entry makes the sum non-finite), the exact test only when the sum is not
    finite (which an overflowing sum of finite entries can also cause)."""
    if x.size < SUM_CHECK_MIN:  # small: the exact test is cheaper than np.errstate
        return bool(_all(np.isfinite(x), axis=None))
    with np.errstate(over="ignore", invalid="ignore"):
        if np.isfinite(np.add.reduce(x, axis=None)):
            return True
    return bool(_all(np.isfinite(x), axis=None))


def default_threads() -> int:
    """Threads of the fused pass for large batches: numba's (``$NUMBA_NUM_THREADS``, else the
    cores of the machine)."""
    return int(numba.config.NUMBA_NUM_THREADS)


def check_threads(threads: object, name: str = "threads") -> int:
    """``threads`` as a validated thread count (a positive integer)."""
    if isinstance(threads, bool) or not isinstance(threads, int | np.integer) or threads < 1:
        raise ConfigError(f"{name} must be a positive integer, got {threads!r}")
    return int(threads)


def _read_only(x: Array) -> Array:
    view = x.view()
    view.flags.writeable = False
    return view


class _Measured:
    """The fused pass's results for one state (q, q̇)."""

    __slots__ = ("obs", "obs_built", "obs_finite", "info_values", "cerr")

    def __init__(self) -> None:
        self.obs: Array | None = None  # observations of the fused pass, not yet handed over
        self.obs_built: Array | None = None  # the last observations the fused pass built
        self.obs_finite = True  # whether all of obs_built is finite
        self.info_values: dict[str, Array] | None = None  # MEASURED_KEYS -> (B,)
        self.cerr: Array | None = None  # |e| per constraint (B, C), read-only


class FormationSim:
    """State (q, q̇) of B copies of one formation, with exact ZOH steps.

    Args:
        formation: the constraint set (shared by all copies).
        masses, friction: plant parameters m_i, D^r_i, each ``(B, N)``.
        target_velocity: v*, ``(B, d)``.
        dt: control period in seconds.
        threads: threads of the fused pass (:meth:`measure`) from
            ``kernels_numba.PARALLEL_MIN_COPIES`` copies on; default :func:`default_threads`.
            The results do not depend on it.
    """

    def __init__(
        self,
        formation: Formation,
        masses: Array,
        friction: Array,
        target_velocity: Array,
        dt: float,
        threads: int | None = None,
    ) -> None:
        self.formation = formation
        self.threads = default_threads() if threads is None else check_threads(threads)
        # C-contiguous float64 (the kernels read them as they are)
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
        self._zoh_tables: tuple[Array, ...] | None = None  # the ZOH kernel's (B, N) tables
        self._step_finite: bool | None = None  # the last step's finiteness, until a write
        self._kernel = kernels_numba.Plan.build(formation, self.obs_builder)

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
        """Hold ``force`` (B, N, d) for one control period (the compiled exact ZOH step, which
        also tells :meth:`all_finite`)."""
        if self._zoh is None:
            self._zoh = ZOHCoefficients.from_params(self._masses, self._friction, self.dt)
            self._zoh_tables = None
        self._memo = None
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
        finite = kernels_numba.zoh_step(
            self._q, self._qdot, force, *self._zoh_tables, unit, q, qdot
        )
        self._q, self._qdot, self._step_finite = q, qdot, finite

    # -------------------------------------------------------------- measured quantities
    def measure(self, obs_dtype: np.dtype | type | None = np.float32) -> None:
        """Run the fused pass: every quantity of :data:`MEASURED_KEYS`, |e| per constraint and,
        unless ``obs_dtype`` is None, the observations in that dtype, in one compiled pass. The
        results are kept for this state: :meth:`infos`, :meth:`hamiltonian` … return them, and
        the next :meth:`observations` call of that dtype takes the observations."""
        m = self._memo
        if m is None:
            m = self._memo = _Measured()
        if obs_dtype is not None and m.obs is not None and m.obs.dtype == obs_dtype:
            obs_dtype = None
        if m.info_values is not None and obs_dtype is None:
            return
        infos, cerr, obs, finite = kernels_numba.measure(
            self._kernel, self._q, self._qdot, self._masses, self._target_velocity, obs_dtype,
            self.threads,
        )  # fmt: skip
        if m.info_values is None:
            cerr.flags.writeable = False  # shared by every caller of this state
            m.cerr = cerr
            m.info_values = dict(zip(MEASURED_KEYS, infos, strict=True))
        if obs is not None:
            m.obs = m.obs_built = obs
            m.obs_finite = bool(_all(finite, axis=None))

    def _info(self, key: str) -> Array:
        m = self._memo
        if m is None or m.info_values is None:
            self.measure(None)
            m = self._memo
        return m.info_values[key]

    def infos(self) -> dict[str, Array]:
        """Every quantity of :data:`MEASURED_KEYS`, each ``(B,)``, in a new dict (from the
        fused pass, run without observations if it has not run for this state)."""
        self._info("hamiltonian")
        return dict(self._memo.info_values)

    def hamiltonian(self) -> Array:
        """H^cl = Σ_i |p_i − m_i v*|²/(2 m_i) + formation energy, ``(B,)`` (docs/theory.md §3;
        :func:`~formation_envs.dynamics.closed_loop_hamiltonian`)."""
        return self._info("hamiltonian")

    def formation_error(self) -> Array:
        """max |e| over all constraints, ``(B,)``."""
        return self._info("formation_error")

    def velocity_error(self) -> Array:
        """max_i |q̇_i − v*|, ``(B,)``."""
        return self._info("velocity_error")

    def min_distance(self) -> Array:
        """Smallest distance between any two agents, ``(B,)`` (exact for every N)."""
        return self._info("min_distance")

    def constraint_errors(self) -> Array:
        """|e| per constraint in ``formation.constraints`` order, ``(B, C)``, read-only; computed
        once per state (the failure-aware infos and the per-agent cost shares both use it)."""
        self._info("hamiltonian")
        return self._memo.cerr

    def min_constraint_distance(self) -> Array:
        """Smallest distance between two agents sharing a constraint, ``(B,)``: where bearings
        and angles become undefined (the termination test)."""
        return self._info("min_constraint_distance")

    def all_finite(self) -> bool:
        """Whether q and q̇ of every copy are finite (free after a step)."""
        if self._step_finite is not None:
            return self._step_finite
        return bool(
            _all(np.isfinite(self._q), axis=None) and _all(np.isfinite(self._qdot), axis=None)
        )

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
            q = np.ascontiguousarray(self._q[index])
            return kernels_numba.measure(
                self._kernel, q, np.ascontiguousarray(self._qdot[index]),
                np.ascontiguousarray(self._masses[index]),
                np.ascontiguousarray(self._target_velocity[index]), dtype, 1,
            )[2]  # fmt: skip
        m = self._memo
        if m is None or m.obs is None or m.obs.dtype != dtype:
            self.measure(dtype)
            m = self._memo
        obs, m.obs = m.obs, None  # handed over once: the caller may write into it
        return obs

    def observations_finite(self, obs: Array) -> bool:
        """Whether every entry of ``obs`` is finite; free for the array the last fused pass
        built (it checked every copy while building it)."""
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

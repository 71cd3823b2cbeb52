"""Batched runtime of the realistic conditions (:mod:`formation_envs.conditions`) for B copies.

:class:`Perturbations` is owned by the :class:`~formation_envs.engine.Engine`: it saturates and
zeroes (failure) the commanded forces, holds the disturbance, draws the plant parameters, keeps
the delay buffer, builds the perturbed observations and the failure-aware infos. The kernels
are pure, batched functions; the equations are in the :mod:`formation_envs.conditions`
docstring and docs/conditions.md. The observations, the actuators, the per-step gust and
delay updates and the condition infos (the failed agents, the active constraints and the
failure-aware values in one call, from the constraint errors of the simulator's fused pass)
come from :mod:`formation_envs.perturbations_numba`; ``tests/oracle.py`` holds the numpy
reference the tests compare them with.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from formation_envs.conditions import FAILURE_WINDOW, Conditions
from formation_envs.constraints import members
from formation_envs.formation import Formation
from formation_envs.observation import ObservationBuilder
from formation_envs.seeding import stream_key, stream_normals

if TYPE_CHECKING:  # config imports conditions; keep the runtime free of import cycles
    from formation_envs.config import EnvConfig
    from formation_envs.core import FormationSim

Array = np.ndarray
_TINY = 1e-12
_or = np.logical_or.reduce  # x.any(axis), without its Python-level dispatch

_NUMBA = None  # formation_envs.perturbations_numba, imported on first use


def _numba_kernels():
    """:mod:`formation_envs.perturbations_numba` (imported on first use: it imports numba; a
    module global, as an import statement inside a per-step method costs a microsecond)."""
    global _NUMBA
    if _NUMBA is None:
        from formation_envs import perturbations_numba

        _NUMBA = perturbations_numba
    return _NUMBA


# --------------------------------------------------------------------------------------------
# Batched kernels
# --------------------------------------------------------------------------------------------


def saturate(force: Array, limit: float, kind: str) -> tuple[Array, Array]:
    """Actuator saturation of forces (..., N, d): the applied ũ and which agents hit the bound."""
    if kind == "norm":
        norm = np.sqrt(np.einsum("...i,...i->...", force, force))
        scale = np.minimum(1.0, limit / np.maximum(norm, _TINY))
        return force * scale[..., None], norm > limit
    return np.clip(force, -limit, limit), np.any(np.abs(force) >= limit, axis=-1)


def ou_coefficients(dt: float, tau: float, std: float) -> tuple[float, float]:
    """(a, b) of the exact OU step g ← a g + b n: a = e^{−dt/τ}, b = σ √(1 − a²)."""
    a = math.exp(-dt / tau)
    return a, std * math.sqrt(-math.expm1(-2.0 * dt / tau))


def constraint_energy_weights(formation: Formation) -> Array:
    """w_c with energy_c = w_c |e_c|² (each type's ``energy_weight``, docs/theory.md §2)."""
    return np.array([c.energy_weight for c in formation.constraints])


def membership(formation: Formation) -> Array:
    """(C, N) bool: constraint c involves agent i."""
    m = np.zeros((len(formation.constraints), formation.n_agents), dtype=bool)
    for ci, c in enumerate(formation.constraints):  # once per formation, not per step
        m[ci, list(members(c))] = True
    return m


# --------------------------------------------------------------------------------------------
# Runtime state of B copies
# --------------------------------------------------------------------------------------------


class Perturbations:
    """Per-copy state of the conditions for B copies, driven by the Engine.

    Draws come only from the copies' own RNGs (``Engine.rngs``): at reset, in this order after
    the random start, plant masses, plant friction, failure agent, failure time and the key of
    the copy's counter-based stream (:func:`~formation_envs.seeding.stream_normals`), whose
    step 0 gives the initial gusts and the first observation noise and whose step t the gust
    increments and observation noise of step t. Options that are off draw nothing.
    """

    def __init__(self, config: EnvConfig, builder: ObservationBuilder, num_envs: int) -> None:
        self.cond: Conditions = config.conditions
        self.config = config
        self.builder = builder
        f = config.formation
        b, n, d = num_envs, f.n_agents, f.dim
        self.num_envs, self.n, self.d = b, n, d
        cond = self.cond
        # the conditions' switches, read every step (plain attributes: Conditions' are properties)
        self._fails, self._saturates = cond.fails, cond.saturates
        self._disturbed, self._delayed = cond.disturbed, cond.delayed
        self._removed = cond.fails and cond.failure.mode == "removed"
        self.wind = cond.wind_vector(d)
        self.ou = ou_coefficients(config.dt, cond.gust_tau, cond.gust_std)
        self.gust = np.zeros((b, n, d))
        self.disturbance = np.zeros((b, n, d))
        # noise: one measurement per ordered pair (i → j) a slot uses; index P = "no member"
        inc = builder.inc
        key1 = inc.agent * n + inc.other1
        valid2 = inc.other2 != inc.agent
        key2 = inc.agent * n + inc.other2
        self._pair_keys = np.unique(np.concatenate([key1, key2[valid2]]))
        p = len(self._pair_keys)
        self._pair1 = np.searchsorted(self._pair_keys, key1)
        self._pair2 = np.where(valid2, np.searchsorted(self._pair_keys, key2), p)
        self.n_pairs = p
        self._noise_size = (2 * p + n) * d if cond.noisy else 0
        self._gust_size = n * d if cond.gust_std > 0 else 0
        self._noise = np.zeros((b, self._noise_size))
        # every step's draws land in one buffer, row k from copy k's own stream (no list)
        self._draws = np.empty((b, self._gust_size + self._noise_size))
        self._keys = np.zeros(b, dtype=np.uint64)  # each copy's stream key for the episode
        self._count = np.zeros(b, dtype=np.int64)  # each copy's step in its stream
        # delay: ring buffer of the last k + 1 states, shared head index
        k = cond.delay_steps
        self._q_hist = np.zeros((k + 1, b, n, d))
        self._v_hist = np.zeros((k + 1, b, n, d))
        self._head = 0
        # failure
        self.fail_agent = np.full(b, -1, dtype=np.intp)
        self.fail_step = np.full(b, np.iinfo(np.int64).max, dtype=np.int64)
        self.member = membership(f)
        self._member_t = self.member.T.astype(np.int64)  # for active(): (N, C) counts
        self._agents = np.arange(n)[None, :]
        self._failed_cache: tuple[bytes, Array] | None = None
        self._active_cache: tuple[Array, Array] | None = None  # (failed() array, its active)
        self._masked_cache: tuple[Array, bool] | None = None  # (failed() array, any failed)
        self.energy_w = constraint_energy_weights(f)
        pairs = f.sensing_pairs
        self._pair_member = np.zeros((len(pairs), len(f.constraints)), dtype=bool)
        lookup = {tuple(pq): k for k, pq in enumerate(pairs.tolist())}
        for ci, c in enumerate(f.constraints):
            for a, bb in c.legs:
                self._pair_member[lookup[tuple(sorted((a, bb)))], ci] = True
        self._sensing = (pairs[:, 0], pairs[:, 1])
        self._all_pairs = np.triu_indices(n, 1) if n <= 256 else self._sensing
        self._kernel_plan: tuple[Array, ...] | None = None  # the numba observe's tables
        self._no_active = np.ones((1, len(self.config.formation.constraints)), dtype=bool)
        self._no_failed = np.zeros((1, self.n), dtype=bool)
        self._no_field = np.empty((0, self.n, self.d))  # the numba advance's "no such output"
        self._pair_tables: tuple[Array, Array, Array] | None = None  # the numba infos' pairs

    # ---------------------------------------------------------------- reset
    def reset(self, idx: Array, rngs: Sequence[np.random.Generator], sim: FormationSim) -> None:
        """Per-episode draws for copies ``idx`` (plant, failure, gusts) and the delay buffer."""
        cond, cfg, n = self.cond, self.config, self.n
        for k in idx.tolist():  # one small draw per resetting copy, from its own stream
            rng = rngs[k]
            if cond.mass_range is not None:
                sim.set_plant(k, masses=cfg.masses * rng.uniform(*cond.mass_range, size=n))
            if cond.friction_range is not None:
                sim.set_plant(k, friction=cfg.friction + rng.uniform(*cond.friction_range, size=n))
            if cond.fails:
                f = cond.failure
                self.fail_agent[k] = rng.integers(n) if f.agent is None else f.agent
                horizon = cfg.max_steps * cfg.dt
                t = rng.uniform(*FAILURE_WINDOW) * horizon if f.time is None else f.time
                self.fail_step[k] = min(math.ceil(t / cfg.dt - 1e-9), cfg.max_steps - 1)
            if self._draws.shape[1]:
                self._keys[k] = stream_key(rng)
        if self._draws.shape[1]:  # step 0 of each copy's stream: initial gusts, first noise
            self._count[idx] = 0
            first = np.empty((len(idx), self._draws.shape[1]))
            stream_normals(self._keys[idx], self._count[idx], first)
            g = self._gust_size
            if g:
                self.gust[idx] = cond.gust_std * first[:, :g].reshape(len(idx), n, self.d)
            self._noise[idx] = first[:, g:]
        self._failed_cache = self._active_cache = self._masked_cache = None
        if cond.disturbed:
            self.disturbance[idx] = self.wind + self.gust[idx]
        if cond.delayed:
            self._q_hist[:, idx] = sim.q[idx]
            self._v_hist[:, idx] = sim.qdot[idx]

    # ---------------------------------------------------------------- step
    def _failed_key(self, steps: Array) -> bytes:
        """What :meth:`failed` depends on: the steps and every copy's failure agent and step."""
        return steps.tobytes() + self.fail_agent.tobytes() + self.fail_step.tobytes()

    def failed(self, steps: Array) -> Array:
        """(B, N) bool: agent i of copy b has failed by step ``steps[b]`` (read-only: a step
        asks several times for the same steps, and gets the same array)."""
        key = self._failed_key(steps)
        cache = self._failed_cache
        if cache is not None and cache[0] == key:
            return cache[1]
        hit = self._agents == self.fail_agent[:, None]
        out = hit & (steps >= self.fail_step)[:, None]
        out.flags.writeable = False
        self._failed_cache = (key, out)
        return out

    def actuate(self, force: Array, steps: Array) -> tuple[Array, Array]:
        """Applied force ũ (B, N, d) from the commanded one, and which agents saturated."""
        if self._saturates:
            fails = self._fails
            failed = self.failed(steps) if fails else self._no_failed
            return _numba_kernels().actuate(
                force, self.cond.force_limit, self.cond.force_limit_kind == "norm", fails, failed
            )
        if self._fails:
            failed = self.failed(steps)
            return np.where(failed[..., None], 0.0, force), np.zeros(force.shape[:2], bool)
        return force, np.zeros(force.shape[:2], dtype=bool)

    def advance(self, sim: FormationSim) -> None:
        """After a plant step: gust OU update, delay buffer push, fresh observation noise."""
        draws = self._draws
        if draws.shape[1]:
            self._count += 1
            stream_normals(self._keys, self._count, draws)
            self._noise = draws[:, self._gust_size :]
        self._step_fields(sim, draws)

    def _step_fields(self, sim: FormationSim, draws: Array) -> None:
        """:meth:`advance`'s gust update, disturbance and delay push in one compiled call (new
        gust and disturbance arrays)."""
        gusty, disturbed, delayed = self._gust_size > 0, self._disturbed, self._delayed
        gust = np.empty_like(self.gust) if gusty else self._no_field
        dist = np.empty_like(self.disturbance) if disturbed else self._no_field
        if delayed:
            self._head = (self._head + 1) % len(self._q_hist)
        a, b = self.ou
        _numba_kernels().advance(
            self.gust, draws, a, b, self.wind, gust, dist, sim._q, sim._qdot, self._q_hist,
            self._v_hist, self._head, delayed,
        )  # fmt: skip
        if gusty:
            self.gust = gust
        if disturbed:
            self.disturbance = dist

    # ---------------------------------------------------------------- measurements
    def measured_state(self, sim: FormationSim) -> tuple[Array, Array]:
        """The (q, q̇) the relative measurements come from: k steps old with a delay."""
        if not self._delayed:
            return sim.q, sim.qdot
        old = (self._head + 1) % (self.cond.delay_steps + 1)  # the oldest entry = k steps ago
        return self._q_hist[old], self._v_hist[old]

    def observe(self, sim: FormationSim, steps: Array, dtype: type = np.float64) -> Array:
        """Observations (B, N, size) with delay, noise and failure masks applied, in ``dtype``
        (computed in float64 by :mod:`formation_envs.perturbations_numba`)."""
        kernel = _numba_kernels()
        cond = self.cond
        if self._kernel_plan is None:
            self._kernel_plan = (*kernel.plan(self.builder), kernel.offsets(self.builder.layout))
        rows, target, static, offs = self._kernel_plan
        qm, vm = self.measured_state(sim)
        failed = self.failed(steps) if self._fails else None
        masked = failed is not None and self._any_failed(failed)
        active = self.active(failed) if masked else self._no_active
        out = np.empty((sim.num_envs, self.n, self.builder.layout.size), dtype)
        kernel.observe(
            qm, vm, sim._qdot, sim._target_velocity, self._noise, cond.obs_noise_std, cond.noisy,
            rows, target, self._pair1, self._pair2, self.n_pairs, static, offs,
            active, masked, failed if masked else self._no_failed, self._removed, out,
        )  # fmt: skip
        return out

    # ---------------------------------------------------------------- failure-aware metrics
    def _any_failed(self, failed: Array) -> bool:
        """Whether some agent of some copy has failed (``failed``: :meth:`failed`'s array)."""
        cache = self._masked_cache
        if cache is not None and cache[0] is failed:
            return cache[1]
        return bool(_or(failed, axis=None))

    def active(self, failed: Array) -> Array:
        """(B, C) bool: constraints none of whose members has failed."""
        cache = self._active_cache
        if cache is not None and cache[0] is failed:  # failed()'s own read-only array
            return cache[1]
        out = ~((failed.astype(np.int64) @ self._member_t) > 0)
        if self._failed_cache is not None and failed is self._failed_cache[1]:
            out.flags.writeable = False
            self._active_cache = (failed, out)
        return out

    def update_infos(
        self, infos: dict[str, Array], sim: FormationSim, steps: Array, sat: Array
    ) -> None:
        """Replace the info quantities by their failure-aware values; add the condition keys
        (one call of the compiled kernel)."""
        if self._fails or self._saturates:
            self._update_infos_numba(infos, sim, steps, sat)

    def _update_infos_numba(
        self, infos: dict[str, Array], sim: FormationSim, steps: Array, sat: Array
    ) -> None:
        """:meth:`update_infos` by one call of the numba kernel (the same numbers); the failed
        agents and the active constraints it finds are what :meth:`failed` and :meth:`active`
        return for these steps (the observations ask next)."""
        if self._pair_tables is None:
            self._pair_tables = (
                np.ascontiguousarray(np.stack(self._sensing, axis=1), dtype=np.int64),
                np.ascontiguousarray(self._pair_member),
                np.ascontiguousarray(np.stack(self._all_pairs, axis=1), dtype=np.int64),
            )
        sensing, pair_member, all_pairs = self._pair_tables
        bsz, n = self.num_envs, self.n
        fails, removed = self._fails, self._removed
        key = self._failed_key(steps) if fails else b""
        failed = np.empty((bsz, n), dtype=np.bool_)
        active = np.empty((bsz, self.member.shape[0]), dtype=np.bool_)
        any_failed = np.empty(bsz, dtype=np.bool_)
        out = np.empty((7, bsz))
        some = _numba_kernels().step_infos(
            steps, self.fail_agent, self.fail_step, self.member, sat, sim.constraint_errors(),
            sim._q, sim._qdot, sim._target_velocity, sim._masses, self.energy_w, sensing,
            pair_member, all_pairs, removed, infos["hamiltonian"], infos["formation_error"],
            infos["velocity_error"], infos["min_distance"], infos["min_constraint_distance"],
            failed, active, any_failed, out,
        )  # fmt: skip
        if self._saturates:
            infos["saturation"] = out[6]
        if not fails:
            return
        failed.flags.writeable = False
        active.flags.writeable = False
        self._failed_cache = (key, failed)
        self._active_cache = (failed, active)
        self._masked_cache = (failed, some)
        infos["failed_agent"] = out[5]
        if some:
            infos["hamiltonian"], infos["formation_error"] = out[0], out[1]
            infos["velocity_error"], infos["min_constraint_distance"] = out[2], out[4]
            if removed:  # the smallest distance changes only when failed agents are removed
                infos["min_distance"] = out[3]

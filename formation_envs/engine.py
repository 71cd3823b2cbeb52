"""Episode logic for B copies at once: resets, rewards, termination and infos, batched.

Every environment form (PettingZoo Parallel, gymnasium centralised, the vector envs) is a thin
API over an :class:`Engine`; the single environments use B = 1, so the physics and the episode
rules are written once. The realistic conditions (``config.conditions``, saturation, mismatch,
noise, disturbances, delay, failure; :mod:`formation_envs.conditions`) live here too, batched,
so every form gets them; with all of them off the engine runs exactly the nominal code path.
"""

from __future__ import annotations

import warnings
from collections.abc import Collection
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np

from formation_envs.config import EnvConfig, check_positions, sample_start
from formation_envs.constraints import einsum
from formation_envs.core import FormationSim
from formation_envs.errors import ActionError, ConfigError, ResetNeededError, did_you_mean
from formation_envs.kernels_numba import ALL_PAIRS_MAX
from formation_envs.perturbations import Perturbations
from formation_envs.proximity import closest_pairs, neighbour_block
from formation_envs.seeding import check_seed

Array = np.ndarray

#: ``x.all()`` over the whole array without the method's Python-level dispatch (H6: a
#: reduction costs microseconds at batch 1, and a step runs several).
_all = partial(np.logical_and.reduce, axis=None)
_any = partial(np.logical_or.reduce, axis=None)

#: dtype kinds an action may have: float, int, unsigned int and bool (0/1, a lossless cast, as
#: gymnasium's ``Box.contains`` has it); never complex (lossy), strings (parsing) or objects.
_REAL_KINDS = frozenset("fiub")


def _where(flat: int, shape: tuple[int, ...] | None) -> str:
    """`` of agent_i (copy b)`` for the flat index of an action array laid out as (B, N, d)."""
    if shape is None:
        return ""
    b, i, _ = np.unravel_index(flat, shape)
    return f" of agent_{i} (copy {b})"


def _is_real(x: Any) -> bool:
    return isinstance(x, int | float | np.integer | np.floating | np.bool_)


def as_action_array(value: Any, what: str, shape: tuple[int, int, int] | None = None) -> Array:
    """``value`` as an array of real numbers (no copy when it already is one: an O(1) dtype
    check), else an :class:`ActionError` naming ``what``. Complex numbers, strings (even numeric
    ones), ``None`` and ragged lists are rejected, never converted; when the array has
    ``shape`` = (B, N, d) elements, the message names the agent (and copy) of the first bad one.
    """
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError) as exc:  # ragged nesting, objects numpy cannot hold
        msg = f"{what} must be an array of numbers, got {value!r:.80} ({exc})"
        raise ActionError(msg) from None
    if arr.dtype.kind in _REAL_KINDS:
        return arr
    if shape is not None and arr.size != int(np.prod(shape)):
        shape = None  # the caller's shape check reports the size; name no agent
    if arr.dtype.kind == "O":
        flat = arr.reshape(-1)
        bad = next((k for k, x in enumerate(flat) if not _is_real(x)), None)
        if bad is None:  # Python ints beyond int64: real, just huge
            with np.errstate(over="ignore"):
                try:
                    return flat.astype(float).reshape(arr.shape)
                except OverflowError:
                    return np.full(arr.shape, np.inf)  # beyond float64: check_force rejects it
        x = flat[bad]
        raise ActionError(
            f"{what}{_where(bad, shape)} must be a real number, got {x!r:.80} ({type(x).__name__})"
        )
    kind = {"c": "complex numbers", "U": "strings", "S": "bytes"}.get(
        arr.dtype.kind, f"dtype {arr.dtype}"
    )
    hint = " (pass the real part, .real, if that is what you mean)" if kind[0] == "c" else ""
    raise ActionError(
        f"{what}{_where(0, shape)} must be real numbers (float or int), got {kind}{hint}"
    )


INFO_KEYS: tuple[str, ...] = (
    "hamiltonian",
    "formation_error",
    "velocity_error",
    "min_distance",
    "min_constraint_distance",
    "control_effort",
    "closest_i",
    "closest_j",
)


def episode_rewards(
    cost: Array, worst: Array, steps: Array, terminated: Array, horizon: int, dt: float
) -> tuple[Array, Array]:
    """Rewards of one step of B copies, and the updated running worst cost (docs/theory.md §9).

    r_k = −dt · c_k with c_k = H^cl + effort_weight · Σ_i |ũ_i|² (``cost``, (B,)) after step
    k = ``steps``. A copy terminated at step k (collision, non-finite state) is also charged
    the rest of its horizon at its worst per-step cost: r_k −= dt · (T − k) · M_k, with
    T = ``horizon`` and M_k = max(c_0, c_1, …, c_k), c_0 = H^cl(s_0) at reset (``worst``
    holds M_{k−1}). Hence no policy gains by ending an episode early: the charged cost is at
    least that of any continuation whose per-step costs stay at or below M_k. A non-finite
    c_k (H^cl overflowing) counts as M_{k−1}. Returns ``(M_k, rewards)``.
    """
    if not _all(np.isfinite(cost)):  # the rare path (H^cl overflowing)
        cost = np.where(np.isfinite(cost), cost, worst)
    worst = np.maximum(worst, cost)
    rewards = -dt * cost
    if _any(terminated):
        remaining = np.maximum(horizon - steps, 0)
        rewards = rewards - np.where(terminated, dt * remaining * worst, 0.0)
    return worst, rewards


def log_transform(cost: Array, scale: float, limit: float) -> Array:
    """ρ(c) = log(1 + min(c, C) / s) (docs/theory.md §12), C = ``limit``, s = ``scale``; a
    non-finite c counts as C, so ρ ∈ [0, ρ(C)]."""
    capped = np.where(cost <= limit, cost, limit)  # NaN compares False: C
    return np.log1p(capped / scale)


def step_rewards(config: EnvConfig, cost: Array) -> Array:
    """The per-step part of the reward, before any termination charge: −dt · c_k
    (``reward="cost"``) or −dt · ρ(c_k) (``reward="log"``)."""
    if config.reward == "cost":
        return -config.dt * cost
    return -config.dt * log_transform(cost, config.reward_scale, config.divergence_cost)


def log_rewards(
    cost: Array,
    steps: Array,
    terminated: Array,
    horizon: int,
    dt: float,
    scale: float,
    limit: float,
) -> Array:
    """Rewards of ``reward="log"`` (docs/theory.md §12): r_k = −dt · ρ(c_k), and a copy
    terminated at step k is also charged the rest of its horizon at ρ's largest value,
    r_k −= dt · (T − k) · ρ(C). Every continuation's per-step values are ≤ ρ(C), so ending
    early never pays."""
    rewards = -dt * log_transform(cost, scale, limit)
    if _any(terminated):
        remaining = np.maximum(horizon - steps, 0)
        rewards = rewards - np.where(terminated, dt * remaining * np.log1p(limit / scale), 0.0)
    return rewards


#: The keys ``reset(options=)`` reads in every env form (the vector envs add ``reset_mask``).
RESET_OPTIONS: tuple[str, ...] = ("initial_positions",)


def render_fps(dt: float) -> int:
    """Frames per second of a real-time video: one frame per control period, round(1/dt)."""
    return max(1, round(1.0 / dt))


def check_reset_options(
    options: dict[str, Any] | None, known: Collection[str], stacklevel: int = 3
) -> dict[str, Any]:
    """``reset(options=)`` as a dict; unknown keys are ignored with a ``UserWarning`` naming
    them and the known ones (the same rule in every env form; PettingZoo's API tests pass
    ``options={"options": 1}``, which must not fail)."""
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise ConfigError(f"reset options must be a dict or None, got {type(options).__name__}")
    unknown = sorted(k for k in options if k not in known)
    if unknown:
        hint = did_you_mean(unknown[0], known)
        warnings.warn(
            f"ignoring unknown reset options {unknown}{hint}; known: {sorted(known)}",
            stacklevel=stacklevel,
        )
    return {k: v for k, v in options.items() if k in known}


@dataclass
class StepResult:
    """Batched outcome of one step; arrays have leading axis B."""

    observations: Array  # (B, N, obs_size) float32
    rewards: Array  # (B,)
    terminated: Array  # (B,) bool
    truncated: Array  # (B,) bool
    infos: dict[str, Array]  # INFO_KEYS -> (B,)
    costs: Array  # (B,) c_k = H^cl + effort_weight · Σ_i |ũ_i|², before any termination charge


class Engine:
    """B copies of one configured task. Each copy has its own RNG stream (``seed + 0`` …).

    Args:
        config: the validated :class:`~formation_envs.config.EnvConfig`.
        num_envs: B.
        threads: threads of the simulator's fused pass (infos and observations) for large
            batches; default numba's (:func:`~formation_envs.core.default_threads`). Results do
            not depend on it.

    Besides the state in ``sim`` (``sim.masses``/``sim.friction`` are the *true* plant values,
    which differ from ``config.masses``/``config.friction`` under model mismatch), the engine
    keeps per copy: ``applied_force`` (B, N, d) of the last step (after saturation and failure,
    without disturbances), ``saturated`` (B, N), ``alive`` (B, N) and ``perturb`` (the
    :class:`~formation_envs.perturbations.Perturbations`, ``None`` when every condition is off).
    """

    def __init__(
        self,
        config: EnvConfig,
        num_envs: int = 1,
        threads: int | None = None,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or num_envs < 1:
            raise ConfigError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.config = config
        self.num_envs = b = int(num_envs)
        n, d = config.n_agents, config.dim
        self.sim = FormationSim(
            config.formation,
            np.broadcast_to(config.masses, (b, n)).copy(),
            np.broadcast_to(config.friction, (b, n)).copy(),
            np.broadcast_to(config.target_velocity, (b, d)).copy(),
            config.dt,
            threads=threads,
        )
        self.layout = config.layout
        self.rngs = [np.random.default_rng() for _ in range(b)]
        self.steps = np.zeros(b, dtype=np.int64)
        self.last_obs = np.zeros((b, n, self.layout.size), dtype=np.float32)
        self.last_force = np.zeros((b, n, d))
        self.applied_force = np.zeros((b, n, d))
        self.saturated = np.zeros((b, n), dtype=bool)
        self.worst_cost = np.zeros(b)  # M_k = max(c_0 … c_k) of the episode (episode_rewards)
        self.started = np.zeros(b, dtype=bool)  # copies reset at least once: step() needs all
        self._all_started = False
        cond = config.conditions
        self.perturb = None if cond.is_nominal else Perturbations(config, self.sim.obs_builder, b)
        self._removes = cond.fails and cond.failure.mode == "removed"

    # ------------------------------------------------------------------ reset
    def seed(self, seed: int | None, index: int) -> None:
        """Restart copy ``index``'s RNG stream from ``seed`` (:func:`~formation_envs.seeding.
        check_seed`)."""
        self.rngs[index] = np.random.default_rng(check_seed(seed))

    def reset(self, indices: Array | None = None, initial_positions: Array | None = None) -> Array:
        """Start new episodes in copies ``indices`` (default: all); returns their observations.

        ``initial_positions`` (N, d) overrides the configured or random start for these copies.
        """
        cfg = self.config
        idx = np.arange(self.num_envs) if indices is None else np.asarray(indices, dtype=np.intp)
        if initial_positions is not None:
            q0 = check_positions(
                initial_positions, cfg.n_agents, cfg.dim, cfg.collision_radius, "initial_positions"
            )
            starts = np.broadcast_to(q0, (len(idx), *q0.shape))
        elif cfg.initial_positions is not None:
            starts = np.broadcast_to(cfg.initial_positions, (len(idx), cfg.n_agents, cfg.dim))
        else:  # one draw per resetting copy, from its own stream (resets are not the hot path)
            starts = np.stack([sample_start(cfg, self.rngs[k]) for k in idx])
        self.sim.set_state(starts, 0.0, idx)
        self.steps[idx] = 0
        self.last_force[idx] = 0.0
        self.applied_force[idx] = 0.0
        self.saturated[idx] = False
        if self.perturb is None:  # only the reset copies' observations (H4: O(len(idx)))
            obs = self.sim.observations(np.float32, index=idx)
        else:
            self.perturb.reset(idx, self.rngs, self.sim)
            obs = self.perturb.observe(self.sim, self.steps, np.float32)[idx]
        if cfg.neighbours:
            obs = self._sense(obs, idx)
        self._check_start(obs, idx, "initial_positions" if initial_positions is not None else None)
        if not self._all_started:  # after the check: a refused start is no episode
            self.started[idx] = True
            self._all_started = bool(self.started.all())
        # c_0 = H^cl(s_0), the start of the running worst per-step cost (episode_rewards);
        # failure-aware (a failure at t = 0) only where a failure can occur
        fails = cfg.conditions.fails
        h0 = self.infos()["hamiltonian"] if fails else self.sim.hamiltonian()
        self.worst_cost[idx] = h0[idx]
        # copy, never write in place: observations returned by step() are views of last_obs
        self.last_obs = self.last_obs.copy()
        self.last_obs[idx] = obs
        return obs

    def _check_start(self, obs: Array, idx: Array, option: str | None) -> None:
        """ConfigError unless the new episodes' observations and H^cl are finite (a backstop:
        make_config's MAX_MAGNITUDE bounds keep every start well inside float32)."""
        if _all(np.isfinite(obs)) and _all(np.isfinite(self.sim.hamiltonian()[idx])):
            return
        what = f"reset option {option}" if option else "the start of this configuration"
        raise ConfigError(
            f"{what} gives non-finite observations or H^cl: magnitudes beyond float32 "
            "(keep positions, velocities and masses within formation_envs.config.MAX_MAGNITUDE)"
        )

    @property
    def alive(self) -> np.ndarray:
        """(B, N) bool: agents that have not failed (all True without a failure condition)."""
        if self.perturb is None or not self.config.conditions.fails:
            return np.ones((self.num_envs, self.config.n_agents), dtype=bool)
        return ~self.perturb.failed(self.steps)

    # ------------------------------------------------------------------ step
    def check_force(self, force: Array) -> Array:
        """Validate a batched action (B, N, d): shape, finiteness, action-space bounds; the
        force u in newtons (a · max_force with ``config.normalize_actions``)."""
        cfg = self.config
        shape = (self.num_envs, cfg.n_agents, cfg.dim)
        # a copy: the engine keeps it (last_force) and zeroes rows of it on reset, which must
        # never write into the caller's action array
        force = np.array(as_action_array(force, "force", shape), dtype=float)
        if force.shape != shape:
            raise ActionError(f"force must have shape {shape}, got {force.shape}")
        bound = cfg.action_bound * (1 + 1e-6)
        # one pass in the usual case: NaN compares False, so this also rejects NaN and ±inf
        if _all(np.abs(force) <= bound):
            if cfg.normalize_actions:
                force *= cfg.max_force
            return force
        bad = ~np.isfinite(force)
        if bad.any():
            b, i, _ = np.argwhere(bad)[0]
            raise ActionError(f"action of agent_{i} (copy {b}) is not finite: NaN or inf")
        b, i, _ = np.argwhere(np.abs(force) > bound)[0]
        raise ActionError(
            f"action of agent_{i} (copy {b}) = {force[b, i]} exceeds the action space "
            f"bound ±{cfg.action_bound}"
        )

    def step(self, force: Array) -> StepResult:
        """Apply a validated force (B, N, d) for one control period, in every copy."""
        cfg = self.config
        if not self._all_started:
            unstarted = np.flatnonzero(~self.started).tolist()
            raise ResetNeededError(
                f"step() before reset(): copies {unstarted} have no episode; call reset() first"
                if self.num_envs > 1
                else "step() before reset(): call reset() first"
            )
        force = self.check_force(force)
        sim = self.sim
        q_prev, qdot_prev = sim._q, sim._qdot  # the plant step replaces, never mutates, them
        pert = self.perturb
        if pert is None:
            applied = force
            sim.step(force)
        else:  # actuators (saturation, failure), then the plant with the disturbance
            applied, self.saturated = pert.actuate(force, self.steps)
            cond = self.config.conditions
            sim.step(applied + pert.disturbance if cond.disturbed else applied)
        self.steps += 1
        self.last_force = force
        self.applied_force = applied
        effort = einsum("bni,bni->b", applied, applied)
        all_finite = sim.all_finite()
        finite = None  # (B,) bool, built only when some copy is broken (the rare path)
        if not all_finite:  # freeze broken copies at their last finite state: no NaN leaks
            finite = sim.is_finite()
            sim.set_state(q_prev[~finite], qdot_prev[~finite], ~finite)
        if pert is not None:
            pert.advance(sim)
        if pert is None:  # compiled: no numpy warnings to silence
            sim.measure(np.float32)
            infos = self.infos(effort)
            obs = sim.observations(np.float32)
        else:
            with np.errstate(over="ignore"):  # a finite float64 state can overflow float32
                infos = self.infos(effort)
                obs = self.perturb.observe(sim, self.steps, np.float32)  # delayed, noisy, masked
        if cfg.neighbours:
            obs = self._sense(obs)
        collided = cfg.collision_key
        hamiltonian = infos["hamiltonian"]
        cost = hamiltonian + cfg.effort_weight * effort  # c_k, the per-step cost
        if all_finite and _all(np.isfinite(cost)) and self._obs_finite(obs):
            # the usual case: every copy is finite, no masking needed (same numbers)
            terminated = infos[collided] < cfg.collision_radius
        else:
            if finite is None:
                finite = np.ones(self.num_envs, dtype=bool)
            finite &= np.isfinite(cost)  # also catches a non-finite H^cl
            finite &= np.all(np.isfinite(obs), axis=(1, 2))
            obs[~finite] = self.last_obs[~finite]
            if not _all(finite):  # a finite state whose H^cl or float32 observation overflows:
                # freeze it too, so the infos are those of the last finite state
                sim.set_state(q_prev[~finite], qdot_prev[~finite], ~finite)
                infos = self.infos(effort)
            terminated = (infos[collided] < cfg.collision_radius) | ~finite
        if cfg.reward == "cost":
            self.worst_cost, rewards = episode_rewards(
                cost, self.worst_cost, self.steps, terminated, cfg.max_steps, cfg.dt
            )
        else:  # "log": the formation diverged once c_k > C (NaN: already terminated)
            terminated = terminated | (cost > cfg.divergence_cost)
            rewards = log_rewards(
                cost, self.steps, terminated, cfg.max_steps, cfg.dt,
                cfg.reward_scale, cfg.divergence_cost,
            )  # fmt: skip
        self.last_obs = obs
        truncated = ~terminated & (self.steps >= cfg.max_steps)
        return StepResult(obs, rewards, terminated, truncated, infos, cost)

    def infos(self, effort: Array | None = None) -> dict[str, Array]:
        """The info quantities of every copy, each ``(B,)``.

        From the simulator's fused pass (:meth:`FormationSim.measure`; inside :meth:`step` the
        same pass also builds the observations :meth:`observations` returns next)."""
        sim = self.sim
        out = sim.infos()
        closest = out.pop("closest_i"), out.pop("closest_j")  # placed last, as INFO_KEYS
        out["control_effort"] = np.zeros(self.num_envs) if effort is None else effort
        if self.perturb is not None:  # failure-aware values, plus the conditions' own keys
            self.perturb.update_infos(out, sim, self.steps, self.saturated)
        if self._removes or self.config.n_agents > ALL_PAIRS_MAX:  # not from the fused pass
            _, i, j = closest_pairs(sim.q, self._present())
            closest = i.astype(float), j.astype(float)
        out["closest_i"], out["closest_j"] = closest
        return out

    def _present(self, idx: Array | None = None) -> Array | None:
        """(B, N) bool: the agents physically present (all but removed failed agents), or None
        when every agent always is."""
        if not self._removes:
            return None
        present = ~self.perturb.failed(self.steps)
        return present if idx is None else present[idx]

    def _sense(self, obs: Array, idx: Array | None = None) -> Array:
        """``obs`` with the neighbour slots appended (:func:`~formation_envs.proximity.
        neighbour_block`, exact and undelayed: proximity sensing is not subject to the
        conditions' noise and delay)."""
        cfg, sim = self.config, self.sim
        q, qdot = (sim.q, sim.qdot) if idx is None else (sim.q[idx], sim.qdot[idx])
        present = self._present(idx)
        block = neighbour_block(q, qdot, cfg.neighbours, cfg.sensing_radius, present)
        out = np.empty((*obs.shape[:-1], self.layout.size), dtype=obs.dtype)
        out[..., : obs.shape[-1]] = obs
        with np.errstate(over="ignore"):
            out[..., obs.shape[-1] :] = block.reshape(*obs.shape[:-1], -1)
        if present is not None:  # a removed agent observes nothing
            out[~present] = 0.0
        return out

    def _obs_finite(self, obs: Array) -> bool:
        """Whether every entry of ``obs`` is finite (free for the fused pass's own array)."""
        if self.perturb is None:
            return self.sim.observations_finite(obs)
        return _all(np.isfinite(obs))

    def observations(self) -> Array:
        """What the agents observe now, ``(B, N, obs_size)`` float32 (noise: the last draw)."""
        if self.perturb is None:
            obs = self.sim.observations(np.float32)  # built in float32 directly (H4)
        else:
            obs = self.perturb.observe(self.sim, self.steps, np.float32)
        return self._sense(obs) if self.config.neighbours else obs


class SingleEngineView:
    """Ground truth of a single env (copy 0 of its ``engine``), shared by both env forms."""

    engine: Engine

    @property
    def sim(self) -> FormationSim:
        return self.engine.sim

    @property
    def positions(self) -> Array:
        """True positions q, ``(N, d)`` (ground truth; agents observe relative quantities)."""
        return self.engine.sim.q[0].copy()

    @property
    def velocities(self) -> Array:
        """True velocities q̇, ``(N, d)`` (ground truth)."""
        return self.engine.sim.qdot[0].copy()

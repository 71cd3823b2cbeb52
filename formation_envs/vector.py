"""Vector environments: B copies of a task stepped in one batched :class:`Engine` call.

Two views of the same batched engine (B = ``num_copies`` formation copies of one configured
task; ``num_envs`` is each library's own count of sub-environments: B for gymnasium, B · N for
stable-baselines3):

* :class:`SharedPolicyVecEnv` — a stable-baselines3 ``VecEnv`` for parameter sharing: every
  (copy c, agent i) pair is one sub-environment, index ``k = c · N + i``, with one agent's local
  observation and one agent's force as its spaces. All agents of a copy share its reward (unless
  ``local_reward`` mixes in each agent's own share of the cost) and its episode end.
* :class:`FormationVectorEnv` — a ``gymnasium.vector.VectorEnv`` of the centralised view
  (:class:`~formation_envs.gym_env.FormationGymEnv`): joint observation ``(N · obs_size,)`` and
  joint action ``(N · d,)`` per copy.

Both reset a finished copy in the same step by default (``AutoresetMode.SAME_STEP``): the
returned observation of that copy is the first of its new episode, and the last observation of
the old one is where each library looks for it (SB3: ``infos[k]["terminal_observation"]``;
gymnasium: ``infos["final_obs"][c]`` with ``infos["final_info"]``). A time-limit end is
reported as a truncation (SB3: ``infos[k]["TimeLimit.truncated"] = True``), never as a
termination, so learners bootstrap it. :class:`FormationVectorEnv` also takes
``autoreset_mode=NEXT_STEP`` (gymnasium's default, needed by gymnasium's vector wrappers such as
``NormalizeObservation``) and ``DISABLED``; TorchRL's ``GymWrapper`` takes ``SAME_STEP`` or
``DISABLED`` only, which is why ``SAME_STEP`` stays the default.

stable-baselines3 is imported only when :class:`SharedPolicyVecEnv` is first used (``import
formation_envs.vector`` does not import torch).

Seeding: copy c is seeded with ``seed + c`` and then draws every random start of its episodes
from its own stream, so copy c of a batched run equals, exactly, a single environment
(``<task>_v0.parallel_env`` or the gymnasium view) reset with ``seed + c`` and given the same
actions — including across autoresets (the single env's next ``reset()`` without a seed).
Seeds are integers in [0, 2**32) (:mod:`formation_envs.seeding`); copy seeds wrap around,
(``seed + c``) mod 2**32, so a seed near the top stays valid for every copy.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from formation_envs.config import EnvConfig, make_config
from formation_envs.cost_shares import LocalRewards, check_local_weight
from formation_envs.engine import (
    RESET_OPTIONS,
    Engine,
    as_action_array,
    check_reset_options,
    render_fps,
)
from formation_envs.errors import (
    ActionError,
    ConfigError,
    unknown_name,
)
from formation_envs.observation import ObservationLayout
from formation_envs.seeding import check_seed, copy_seed

Array = np.ndarray


def _check_num_copies(num_copies: Any, name: str = "num_copies") -> int:
    if (
        isinstance(num_copies, bool)
        or not isinstance(num_copies, int | np.integer)
        or num_copies < 1
    ):
        raise ConfigError(f"{name} must be a positive integer, got {num_copies!r}")
    return int(num_copies)


def _resolve_num_copies(num_copies: Any, num_envs: Any) -> int:
    """``num_copies``, or the deprecated keyword ``num_envs=`` that meant the same (B)."""
    if num_envs is None:
        if num_copies is None:
            raise ConfigError("give num_copies (the number of formation copies B)")
        return _check_num_copies(num_copies)
    if num_copies is not None:
        raise ConfigError("give num_copies only (num_envs= is its old name)")
    warnings.warn(
        "num_envs= (formation copies) is now num_copies=; num_envs is the sub-environment "
        "count B · N of a SharedPolicyVecEnv",
        DeprecationWarning,
        stacklevel=3,
    )
    return _check_num_copies(num_envs, "num_envs")


class _BatchedTask:
    """What both vector views share: the config, the engine, spaces and per-copy seeding."""

    def _setup(
        self,
        task: str,
        num_copies: int,
        env_kwargs: dict[str, Any],
        render_modes: Sequence[str] = (),
        threads: int | None = None,
    ) -> None:
        mode = env_kwargs.pop("render_mode", None)
        if mode is not None and mode not in render_modes:
            raise ConfigError(
                f"render_mode must be one of {list(render_modes)} or None for "
                f"{type(self).__name__}, got {mode!r}"
            )
        self.render_mode = mode
        self._renderer = None
        self.task = task
        self.num_copies = _check_num_copies(num_copies)
        self.config: EnvConfig = make_config(task, **env_kwargs)
        self.engine = Engine(self.config, self.num_copies, threads=threads)
        self.layout: ObservationLayout = self.config.layout
        self.n_agents = self.config.n_agents
        self.possible_agents = [f"agent_{i}" for i in range(self.n_agents)]
        self._pending_seeds: list[int | None] = [None] * self.num_copies

    @property
    def n_copies(self) -> int:
        """B, the number of formation copies (old name of :attr:`num_copies`)."""
        return self.num_copies

    @property
    def formation(self):
        return self.config.formation

    def agent_action_space(self, agent: str) -> spaces.Box:
        """One agent's action space ``Box(−max_force, max_force, (d,))`` (``[−1, 1]^d`` with
        ``normalize_actions``), as in the PettingZoo form; lets
        ``baselines.PassivityController(venv, saturate=True)`` read its bounds."""
        if agent not in self.possible_agents:
            raise unknown_name("agent", agent, self.possible_agents)
        bound = self.config.action_bound
        return spaces.Box(-bound, bound, (self.config.dim,), np.float32)

    @property
    def positions(self) -> Array:
        """True positions q of every copy, ``(B, N, d)`` (ground truth)."""
        return self.engine.sim.q.copy()

    @property
    def velocities(self) -> Array:
        """True velocities q̇ of every copy, ``(B, N, d)`` (ground truth)."""
        return self.engine.sim.qdot.copy()

    def _copy_seeds(self, seed: Any, per_copy: bool = False) -> list[int | None]:
        """``seed`` → one seed per copy: an int s gives (s + c) mod 2**32
        (:func:`~formation_envs.seeding.copy_seed`); with ``per_copy``, a list (tuple, 1-D
        array) of one seed or ``None`` per copy is taken as is."""
        b = self.num_copies
        if per_copy and isinstance(seed, list | tuple | np.ndarray):
            seeds = list(seed)
            if len(seeds) != b:
                raise ConfigError(f"a list of seeds must have one per copy ({b}), got {len(seeds)}")
            return [check_seed(s, f"seed[{c}]") for c, s in enumerate(seeds)]
        s = check_seed(seed)
        return [None] * b if s is None else [copy_seed(s, c) for c in range(b)]

    def _reset_copies(
        self, indices: Array, seeds: Sequence[int | None], positions: Array | None = None
    ) -> Array:
        """Reseed (where a seed is given) and reset copies ``indices``; their observations."""
        for c, s in zip(indices.tolist(), seeds, strict=True):
            if s is not None:
                self.engine.seed(s, c)
        return self.engine.reset(indices=indices, initial_positions=positions)

    def copy_frames(self) -> list[Array]:
        """One ``rgb_array`` frame per copy (``render_mode="rgb_array"``), drawn by one
        :class:`~formation_envs.render.FormationRenderer`."""
        if self.render_mode != "rgb_array":
            raise ConfigError(
                f"{type(self).__name__} draws frames only with render_mode='rgb_array', "
                f"got render_mode={self.render_mode!r}"
            )
        if self._renderer is None:
            from formation_envs.render import FormationRenderer

            self._renderer = FormationRenderer(self.config.formation, "rgb_array")
        q, v, dt = self.engine.sim.q, self.config.target_velocity, self.config.dt
        steps = self.engine.steps
        return [self._renderer.draw(q[c], v, int(steps[c]) * dt) for c in range(self.num_copies)]


# ============================================================================================
# stable-baselines3: one sub-environment per (copy, agent), for parameter sharing
# ============================================================================================


class _SharedPolicyVecEnv(_BatchedTask):
    """B copies × N agents as one SB3 ``VecEnv`` of ``B · N`` sub-environments.

    Sub-environment ``k = c · N + i`` is agent i of copy c. Observation space: one agent's local
    observation ``Box(−inf, inf, (obs_size,), float32)`` (named slices: ``venv.layout``);
    action space: one agent's force ``Box(−max_force, max_force, (d,), float32)``. All copies
    are stepped in one :meth:`Engine.step` call; a finished copy is reset in the same step
    (its agents' ``infos[k]["terminal_observation"]`` hold their last observations), and a
    time-limit end sets ``infos[k]["TimeLimit.truncated"] = True``. Every ``infos[k]`` also
    holds the engine's info keys for copy c.

    Episode statistics, once per formation episode: when copy c ends, the info of its first
    agent's sub-environment (``k = c · N``) holds ``"episode" = {"r": return, "l": length, "t":
    seconds}`` (SB3's ``Monitor`` layout; the return is the formation's, the shared reward summed
    over the episode), so SB3's learners log ``rollout/ep_rew_mean`` per formation episode with
    no wrapper. Do not wrap in ``VecMonitor``: it adds ``"episode"`` to every agent's
    sub-environment (N entries per formation episode). ``evaluate_policy`` counts sub-environment
    episodes: ``n_eval_episodes = K · N`` evaluates K formation episodes (each appears N times,
    so its mean and std are those of the K formation episodes).

    Video: ``render_mode="rgb_array"``; ``get_images()`` gives copy c's frame for each of its
    sub-environments and ``render()`` tiles one frame per copy (SB3's ``VecVideoRecorder``).

    ``num_copies`` is B; ``num_envs`` is SB3's sub-environment count ``B · N``.

    Args:
        task: task name (``"distance"`` …).
        num_copies: number of formation copies B (the VecEnv has ``B · N`` sub-environments).
            The old keyword ``num_envs=`` still means B, with a ``DeprecationWarning``.
        seed: an integer in [0, 2**32) (:mod:`formation_envs.seeding`); copy c is seeded with
            (``seed + c``) mod 2**32 at the first :meth:`reset`.
        threads: threads of the engine's fused pass for large batches (default numba's,
            ``$NUMBA_NUM_THREADS``); results do not depend on it.
        local_reward: β ∈ [0, 1]; with β > 0 each agent's reward mixes in its own share of the
            copy's per-step cost (:mod:`formation_envs.cost_shares`; the agents' rewards still
            average to the shared reward, and ``"episode"`` returns stay the formation's).
            Default 0: every agent gets the shared reward.
        **env_kwargs: the task's keyword arguments (as for ``<task>_v0.parallel_env``).
    """

    def __init__(
        self,
        task: str,
        num_copies: int | None = None,
        seed: int | None = None,
        *,
        num_envs: int | None = None,
        threads: int | None = None,
        local_reward: float = 0.0,
        **env_kwargs: Any,
    ) -> None:
        self.local_reward = check_local_weight(local_reward)
        self._setup(
            task,
            _resolve_num_copies(num_copies, num_envs),
            env_kwargs,
            ("rgb_array",),
            threads,
        )
        cfg, n = self.config, self.n_agents
        obs_space = spaces.Box(-np.inf, np.inf, (self.layout.size,), np.float32)
        bound = cfg.action_bound
        act_space = spaces.Box(-bound, bound, (cfg.dim,), np.float32)
        super().__init__(self.num_copies * n, obs_space, act_space)  # SB3's VecEnv
        self.metadata = {**self.metadata, "render_fps": render_fps(cfg.dt)}
        self._actions: tuple[Any] | None = None  # (actions,): None itself is a (bad) action
        self._copy_of = np.repeat(np.arange(self.num_copies), n)  # sub-env k -> copy c
        self._episode_return = np.zeros(self.num_copies)
        self._episode_length = np.zeros(self.num_copies, dtype=np.int64)
        self._t_start = time.time()
        self._rewards = LocalRewards(cfg, self.local_reward)
        if seed is not None:
            self.seed(seed)

    # ---------------------------------------------------------------- seeding / reset
    def seed(self, seed: int | None = None) -> list[int | None]:
        """Seed copy c with (``seed + c``) mod 2**32 at the next :meth:`reset` (SB3 semantics);
        returns the seed of every sub-environment (the agents of a copy share its seed)."""
        if seed is None:
            seed = int(np.random.default_rng().integers(0, np.iinfo(np.uint32).max))
        self._pending_seeds = self._copy_seeds(seed)
        self._seeds = [self._pending_seeds[c] for c in self._copy_of.tolist()]
        return list(self._seeds)

    def reset(self) -> Array:
        """Reset every copy; observations ``(B · N, obs_size)`` float32.

        Options set with ``set_options`` are read per copy from its agent-0 sub-environment:
        ``initial_positions`` (N, d) is the only one.
        """
        options = [
            check_reset_options(self._options[c * self.n_agents], RESET_OPTIONS, stacklevel=2)
            for c in range(self.num_copies)
        ]
        seeds = self._pending_seeds
        fixed = [c for c, o in enumerate(options) if "initial_positions" in o]
        free = np.array([c for c in range(self.num_copies) if c not in set(fixed)], dtype=np.intp)
        obs = np.empty((self.num_copies, self.n_agents, self.layout.size), dtype=np.float32)
        if free.size:
            obs[free] = self._reset_copies(free, [seeds[c] for c in free.tolist()])
        for c in fixed:
            idx = np.array([c], dtype=np.intp)
            obs[c] = self._reset_copies(idx, [seeds[c]], options[c]["initial_positions"])[0]
        self._pending_seeds = [None] * self.num_copies
        self._episode_return[:] = 0.0
        self._episode_length[:] = 0
        self._reset_seeds()
        self._reset_options()
        info = self.engine.infos()
        self.reset_infos = self._info_dicts(info)
        return obs.reshape(self.num_envs, -1)

    # ---------------------------------------------------------------- step
    def step_async(self, actions: Array) -> None:
        self._actions = (actions,)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async()")
        n, d = self.n_agents, self.config.dim
        (actions,), self._actions = self._actions, None
        actions = as_action_array(actions, "action", (self.num_copies, n, d))
        if actions.shape != (self.num_envs, d):
            raise ActionError(
                f"actions must have shape ({self.num_envs}, {d}) (one force per sub-env), "
                f"got {actions.shape}"
            )
        res = self.engine.step(actions.reshape(self.num_copies, n, d))
        rewards = self._agent_rewards(res)  # from the state before the resets below
        done = res.terminated | res.truncated
        obs = res.observations
        infos = self._info_dicts(res.infos)
        self._episode_return += res.rewards
        self._episode_length += 1
        finished = np.flatnonzero(done).tolist()
        if finished:  # bookkeeping for finished copies only, not physics
            trunc = res.truncated.tolist()
            elapsed = round(time.time() - self._t_start, 6)
            for c in finished:
                for i in range(n):
                    info = infos[c * n + i]
                    info["terminal_observation"] = obs[c, i].copy()
                    info["TimeLimit.truncated"] = trunc[c]
                infos[c * n]["episode"] = {  # once per formation episode (SB3's Monitor layout)
                    "r": float(self._episode_return[c]),
                    "l": int(self._episode_length[c]),
                    "t": elapsed,
                }
            self._episode_return[done] = 0.0
            self._episode_length[done] = 0
            # terminal observations are copied out above; reset in the same step
            self.engine.reset(indices=np.array(finished, dtype=np.intp))
            obs = self.engine.last_obs  # a fresh array: the step's, with the new starts' rows
        return obs.reshape(self.num_envs, -1), rewards, np.repeat(done, n), infos

    def continue_episodes(self, returns: Array, lengths: Array) -> None:
        """Episodes in progress that were stepped on :attr:`engine` directly (e.g. the warm-up of
        ``formation_rl.stagger``): their return and length so far, (B,) each, so that the
        ``"episode"`` info at their end covers the whole episode."""
        self._episode_return = np.array(returns, dtype=float).reshape(self.num_copies)
        self._episode_length = np.array(lengths, dtype=np.int64).reshape(self.num_copies)

    def _agent_rewards(self, res) -> Array:
        """Sub-env rewards (B · N,): the copy's team reward, or with ``local_reward`` β > 0
        each agent's share (:mod:`formation_envs.cost_shares`)."""
        return self._rewards(self.engine, res).reshape(-1)

    def _info_dicts(self, info: dict[str, Array]) -> list[dict[str, Any]]:
        """Per sub-environment info dicts: copy c's engine infos for each of its agents."""
        keys = list(info)
        # one (keys, B) array and one tolist(); each sub-env gets its own copy of its copy's dict
        rows = np.array([info[k] for k in keys], dtype=float).T.tolist()
        out: list[dict[str, Any]] = []
        add, others = out.append, range(self.n_agents - 1)
        for vals in rows:  # one dict per copy for its first agent, copies for the others
            first = dict(zip(keys, vals, strict=True))
            add(first)
            for _ in others:
                add(first.copy())
        return out

    # ---------------------------------------------------------------- VecEnv plumbing
    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def get_images(self) -> Sequence[Array | None]:
        """Copy c's frame for each of its N sub-environments (``render_mode="rgb_array"``);
        ``None`` per sub-environment without a render mode."""
        if self.render_mode is None:
            return [None] * self.num_envs
        frames = self.copy_frames()
        return [frames[c] for c in self._copy_of.tolist()]

    def render(self, mode: str | None = None) -> Array | None:
        """One frame per copy, tiled (SB3's ``tile_images``); ``None`` without a render mode."""
        if mode not in (None, self.render_mode) or self.render_mode is None:
            return super().render(mode)  # SB3's warnings for a mode it cannot draw
        from stable_baselines3.common.vec_env.base_vec_env import tile_images

        return tile_images(self.copy_frames())

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        """The attribute of the shared batched env, once per requested sub-environment."""
        value = getattr(self, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        """Set an attribute of the shared env; all sub-environments share it, so ``indices``
        must select all of them."""
        chosen = list(self._get_indices(indices))
        if sorted(chosen) != list(range(self.num_envs)):
            raise ConfigError(
                "SharedPolicyVecEnv sub-environments share one batched env: set_attr applies to "
                "all of them; call it with indices=None"
            )
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        """Call a method of the shared env once; its result is repeated per sub-environment."""
        chosen = list(self._get_indices(indices))
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result for _ in chosen]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def copy_view(self, flat: Array) -> Array:
        """``(B · N, …)`` per sub-environment → ``(B, N, …)`` per copy (e.g. for a baseline)."""
        flat = np.asarray(flat)
        return flat.reshape(self.num_copies, self.n_agents, *flat.shape[1:])


# ============================================================================================
# gymnasium: the centralised view of B copies
# ============================================================================================


class FormationVectorEnv(_BatchedTask, VectorEnv):
    """B copies of the centralised view as one ``gymnasium.vector.VectorEnv``.

    ``single_observation_space``: ``Box(−inf, inf, (N · obs_size,), float32)`` (agents' local
    observations stacked, as :class:`~formation_envs.gym_env.FormationGymEnv`);
    ``single_action_space``: ``Box(−max_force, max_force, (N · d,), float32)`` (``[−1, 1]``
    with ``normalize_actions=True``).

    ``autoreset_mode`` (also ``metadata["autoreset_mode"]``), gymnasium's semantics exactly:

    * ``SAME_STEP`` (default): a copy that ends is reset in the same step;
      ``infos["final_obs"]`` (object array, ``None`` for copies that did not end) holds its last
      observation and ``infos["final_info"]`` its last infos, with gymnasium's ``_key`` masks.
      The step infos of a reset copy are those of its new episode's start, as in
      ``SyncVectorEnv``. TorchRL's ``GymWrapper`` needs this mode (or ``DISABLED``).
    * ``NEXT_STEP`` (gymnasium's default; its vector wrappers ``NormalizeObservation``,
      ``FlattenObservation``, ``TransformObservation`` … need it): the step that ends a copy
      returns its last observation; the next step ignores that copy's action and returns the
      first observation of its new episode, reward 0, ``terminated = truncated = False``.
    * ``DISABLED``: a copy that ends stays ended until ``reset(options={"reset_mask": …})``;
      stepping it before raises ``ActionError``.

    In every mode copy c's episodes equal a single env's (seeded ``seed + c``) exactly.

    Args:
        task: task name; num_envs: B (gymnasium's name; ``num_copies`` is the same number);
        seed: an integer in [0, 2**32); copy c is seeded with (``seed + c``) mod 2**32 at the
        first :meth:`reset` (unless ``reset`` is given a seed); autoreset_mode: an
        ``AutoresetMode`` or its value (``"SameStep"`` …);
        max_episode_steps: gymnasium's name of ``max_steps`` (``gym.make_vec`` passes the
        registered one unless you give it); threads: threads of the engine's fused pass for
        large batches (default numba's, ``$NUMBA_NUM_THREADS``), results do not depend on it;
        **env_kwargs: the task's arguments.
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self,
        task: str,
        num_envs: int,
        seed: int | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP,
        max_episode_steps: int | None = None,
        *,
        threads: int | None = None,
        **env_kwargs: Any,
    ) -> None:
        try:
            self.autoreset_mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise ConfigError(
                f"autoreset_mode must be one of {[m.value for m in AutoresetMode]} (an "
                f"AutoresetMode), got {autoreset_mode!r}"
            ) from None
        if max_episode_steps is not None:
            steps = env_kwargs.get("max_steps", env_kwargs.get("max_cycles"))
            if steps is not None and steps != max_episode_steps:
                raise ConfigError(
                    f"max_episode_steps={max_episode_steps!r} and max_steps={steps!r} differ "
                    "(gym.make_vec passes the registered max_episode_steps unless you give it): "
                    "give one of them, or both equal"
                )
            env_kwargs["max_steps"] = max_episode_steps
            env_kwargs.pop("max_cycles", None)
        self._setup(task, num_envs, env_kwargs, threads=threads)
        self.num_envs = self.num_copies
        cfg, n = self.config, self.n_agents
        self.single_observation_space = spaces.Box(
            -np.inf, np.inf, (n * self.layout.size,), np.float32
        )
        bound = cfg.action_bound
        self.single_action_space = spaces.Box(-bound, bound, (n * cfg.dim,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.metadata = {
            **type(self).metadata,
            "autoreset_mode": self.autoreset_mode,
            "render_fps": render_fps(cfg.dt),
        }
        # NEXT_STEP: copies to reset at the next step; DISABLED: copies that ended
        self._ended = np.zeros(self.num_copies, dtype=bool)
        if seed is not None:
            self._pending_seeds = self._copy_seeds(seed)

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[Array, dict[str, Any]]:
        """Reset all copies (or ``options["reset_mask"]``'s); seed: an int s → (s + c) mod 2**32,
        or a list of one per copy (gymnasium's convention; each an int in [0, 2**32) or
        ``None``). ``options["initial_positions"]`` (N, d) fixes the start of the reset copies.
        """
        options = check_reset_options(options, ("reset_mask", *RESET_OPTIONS))
        if seed is not None:
            seeds = self._copy_seeds(seed, per_copy=True)
            per_copy = isinstance(seed, list | tuple | np.ndarray)
            super().reset(seed=None if per_copy else seeds[0])  # gymnasium's: Python ints only
        else:
            seeds = self._pending_seeds
        self._pending_seeds = [None] * self.num_copies
        mask = options.get("reset_mask")
        if mask is None:
            mask = np.ones(self.num_copies, dtype=bool)
        else:
            mask = np.asarray(mask)
            if mask.dtype != np.bool_ or mask.shape != (self.num_copies,) or not mask.any():
                raise ConfigError(
                    f"options['reset_mask'] must be a bool array of shape ({self.num_copies},) "
                    "with at least one True"
                )
        self._ended[mask] = False
        idx = np.flatnonzero(mask)
        obs = self._reset_copies(
            idx, [seeds[c] for c in idx.tolist()], options.get("initial_positions")
        )
        info = self._masked(self.engine.infos(), mask)
        if mask.all():
            return obs.reshape(self.num_copies, -1), info
        out = self.engine.last_obs.reshape(self.num_copies, -1).copy()
        return out, info

    def step(self, actions: Array) -> tuple[Array, Array, Array, Array, dict[str, Any]]:
        n, d, b = self.n_agents, self.config.dim, self.num_copies
        actions = as_action_array(actions, "action", (b, n, d))
        if actions.shape != (b, n * d):
            raise ActionError(f"actions must have shape ({b}, {n * d}), got {actions.shape}")
        mode = self.autoreset_mode
        if mode is AutoresetMode.NEXT_STEP:
            return self._step_next(actions.reshape(b, n, d))
        if mode is AutoresetMode.DISABLED and self._ended.any():
            raise ActionError(
                f"copies {np.flatnonzero(self._ended).tolist()} have ended "
                "(autoreset_mode=DISABLED): reset them with options={'reset_mask': ...} first"
            )
        res = self.engine.step(actions.reshape(b, n, d))
        done = res.terminated | res.truncated
        obs = res.observations.reshape(b, -1)
        if mode is AutoresetMode.DISABLED:
            self._ended = done
            return obs, res.rewards, res.terminated, res.truncated, self._masked(res.infos, None)
        infos = dict(res.infos)
        if done.any():
            idx = np.flatnonzero(done)
            final_obs = np.full(b, None, dtype=object)
            for c in idx.tolist():
                final_obs[c] = obs[c].copy()
            infos = self._masked(res.infos, np.ones(b, dtype=bool))
            infos["final_obs"] = final_obs
            infos["_final_obs"] = done.copy()
            infos["final_info"] = self._masked(res.infos, done)
            infos["_final_info"] = done.copy()
            self.engine.reset(indices=idx)
            obs = self.engine.last_obs.reshape(b, -1)  # fresh: the step's, new starts' rows
            self._start_infos(infos, idx)
            return obs, res.rewards, res.terminated, res.truncated, infos
        return obs, res.rewards, res.terminated, res.truncated, self._masked(infos, None)

    def _step_next(self, force: Array) -> tuple[Array, Array, Array, Array, dict[str, Any]]:
        """``NEXT_STEP``: copies that ended last step are reset now, the others stepped.

        All copies go through one engine step; a resetting copy gets zero force, and the reset
        overwrites whatever that step did to it. A step draws nothing from the copies'
        generators (the conditions' per-step normals are a function of each copy's stream key
        and step, :func:`~formation_envs.seeding.stream_normals`), so the reset's draws are a
        single env's.
        """
        pending = self._ended
        idx = np.flatnonzero(pending)
        if idx.size:
            force = force.copy()
            force[idx] = 0.0
        res = self.engine.step(force)
        rewards, terminated, truncated = res.rewards, res.terminated, res.truncated
        infos = self._masked(res.infos, None)
        if idx.size:
            self.engine.reset(indices=idx)
            rewards, terminated, truncated = rewards.copy(), terminated.copy(), truncated.copy()
            rewards[idx] = 0.0
            terminated[idx] = False
            truncated[idx] = False
            self._start_infos(infos, idx)
        self._ended = terminated | truncated
        obs = self.engine.last_obs.reshape(self.num_copies, -1)
        return obs, rewards, terminated, truncated, infos

    def _start_infos(self, infos: dict[str, Any], idx: Array) -> None:
        """Copies ``idx`` (just reset) report their new episode's start infos."""
        start = self.engine.infos()
        for k, v in start.items():
            if k in infos:
                infos[k] = np.array(infos[k], copy=True)
                infos[k][idx] = np.asarray(v)[idx]

    @staticmethod
    def _masked(info: dict[str, Array], mask: Array | None) -> dict[str, Any]:
        """gymnasium's vector info layout: ``key`` → array, ``_key`` → which copies have it."""
        out: dict[str, Any] = {}
        for k, v in info.items():
            v = np.asarray(v)
            if mask is None:  # every copy has it: the engine's fresh arrays, one shared mask
                out[k] = v
                out[f"_{k}"] = np.ones(v.shape[0], dtype=bool)
            else:
                rows = mask.reshape(-1, *([1] * (v.ndim - 1)))  # per-copy, any trailing shape
                out[k] = np.where(rows, v, np.zeros_like(v))
                out[f"_{k}"] = mask.copy()
        return out


def make_vector_env(
    task: str,
    num_copies: int | None = None,
    seed: int | None = None,
    *,
    shared_policy: bool = False,
    num_envs: int | None = None,
    **env_kwargs: Any,
) -> FormationVectorEnv | _SharedPolicyVecEnv:
    """A batched env of ``num_copies`` formation copies: gymnasium's centralised
    :class:`FormationVectorEnv` (default) or, with ``shared_policy=True``, SB3's per-agent
    :class:`SharedPolicyVecEnv`. ``num_envs=`` is the deprecated name of ``num_copies``."""
    b = _resolve_num_copies(num_copies, num_envs)
    if shared_policy:
        from formation_envs.sb3 import SharedPolicyVecEnv  # imports stable-baselines3

        return SharedPolicyVecEnv(task, b, seed=seed, **env_kwargs)
    return FormationVectorEnv(task, b, seed=seed, **env_kwargs)

"""Residual and pure-RL wrappers of the three env forms, by composition (no SB3 subclassing).

Each wrapper exposes unit actions a ∈ [−1, 1]^d per agent and applies the
:class:`~formation_rl.action_maps.ActionMap` (residual: u = clip(u^base + σ_res · a, ±ū); pure:
u = σ_pure · a; passive: the residual scaled to fit each agent's energy tank; optional
observation [o_i, u^base_i], and T_i / T_max in passive mode) through
:func:`~formation_rl.action_maps.compose_force` and
:func:`~formation_rl.action_maps.learner_obs`, with u^base from
:func:`~formation_rl.baseline.baseline_controller` and the tanks of :mod:`formation_rl.tank`.
In passive mode the tanks are refilled to T_0 at every episode start and each step reports the
levels (J) as ``"tank"``: ``infos[agent]["tank"]`` (PettingZoo), ``info["tank"]`` ``(N,)``
(gymnasium), ``infos[k]["tank"]`` of agent i of copy c (VecEnv).

* :class:`ResidualParallelEnv`: a PettingZoo Parallel env (agent dicts);
* :class:`ResidualGymWrapper`: the centralised ``gymnasium.make`` view (joint action (N · d,));
* :class:`ResidualVecEnv`: an SB3 ``VecEnvWrapper`` around
  :class:`~formation_envs.vector.SharedPolicyVecEnv` (sub-env k = c · N + i).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pettingzoo.utils.wrappers import BaseParallelWrapper

from formation_rl.action_maps import (
    BASELINE_MODES,
    action_bound,
    compose_force,
    learner_obs,
    make_action_map,
)
from formation_rl.baseline import baseline_controller
from formation_rl.tank import make_tanks

Array = np.ndarray


def _unit_box(shape: tuple[int, ...]) -> spaces.Box:
    return spaces.Box(-1.0, 1.0, shape, np.float32)


def _learner_box(size: int) -> spaces.Box:
    return spaces.Box(-np.inf, np.inf, (size,), np.float32)


# =============================================================================== PettingZoo
class ResidualParallelEnv(BaseParallelWrapper):
    """A PettingZoo Parallel env whose actions are unit actions a_i (see action_maps).

    Args:
        env: a task's ``parallel_env(...)`` (or a wrapper of one).
        mode, scale, augment, tank_capacity, tank_initial: see :func:`make_action_map`.
        base: the gains of u^base, ``"paper"`` or ``"tuned"``
            (:func:`~formation_rl.baseline.base_gains`).
        barrier: u^base with the collision barrier (docs/theory.md §11; the env needs
            neighbour slots, ``neighbours=k``).
    """

    def __init__(
        self,
        env,
        mode: str = "residual",
        scale: float | None = None,
        augment: bool = False,
        tank_capacity: float | None = None,
        tank_initial: float | None = None,
        base: str = "paper",
        barrier: bool = False,
    ) -> None:
        super().__init__(env)
        inner = env.unwrapped
        cfg = inner.config
        bound = action_bound(env.action_space(inner.possible_agents[0]))
        self.action_map = make_action_map(
            cfg, bound, mode, scale, augment, tank_capacity, tank_initial
        )
        self.controller = baseline_controller(cfg, inner.layout, bound, base, barrier)
        self.tanks = make_tanks(cfg, self.action_map)
        self.size = inner.layout.size
        act = _unit_box((cfg.dim,))
        obs = _learner_box(self.size + self.action_map.extra_obs(cfg.dim))
        self.action_spaces = {a: act for a in inner.possible_agents}
        self.observation_spaces = {a: obs for a in inner.possible_agents}
        self._obs: dict[str, Array] = {}

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def _full(self, per_agent: dict[str, Array], width: int) -> Array:
        """Agent dict → (1, N, width), zero rows for absent (removed) agents."""
        out = np.zeros((1, len(self.controller.agents), width))
        index = self.env.unwrapped.agent_index
        for a, v in per_agent.items():  # dict → array: O(N) bookkeeping, not physics
            out[0, index[a]] = v
        return out

    def _wrap_obs(self, obs: dict[str, Array]) -> dict[str, Array]:
        self._obs = obs
        amap = self.action_map
        if not (amap.augment or amap.mode == "passive") or not obs:
            return obs
        full = self._full(obs, self.size)
        base = self.controller.batch(full) if amap.augment else None
        frac = None if self.tanks is None else self.tanks.fraction
        wrapped = learner_obs(amap, full, base, frac)[0]
        index = self.env.unwrapped.agent_index  # name -> row, a dict (no list scans per step)
        return {a: wrapped[index[a]] for a in obs}

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        if self.tanks is not None:
            self.tanks.reset()
            for a in infos:
                infos[a]["tank"] = float(self.tanks.levels[0, self.env.unwrapped.agent_index[a]])
        return self._wrap_obs(obs), infos

    def step(self, actions: dict[str, Array]):
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict agent -> action, got {type(actions)}")
        names = [a for a in self._obs if a in actions]
        missing = [a for a in self._obs if a not in actions]
        if missing:
            raise ValueError(f"actions must name every live agent: missing {missing}")
        d = self.env.unwrapped.config.dim
        obs = self._full(self._obs, self.size)
        act = self._full({a: np.asarray(actions[a], dtype=float) for a in names}, d)
        amap = self.action_map
        base = self.controller.batch(obs) if amap.mode in BASELINE_MODES else None
        xi = obs[..., self.controller.layout.velocity_error]
        force = compose_force(amap, base, act, self.tanks, xi)[0]
        index = self.env.unwrapped.agent_index
        obs, rew, term, trunc, infos = self.env.step(
            {a: force[index[a]].astype(np.float32) for a in names}
        )
        if self.tanks is not None:
            for a in infos:
                infos[a]["tank"] = float(self.tanks.levels[0, index[a]])
        return self._wrap_obs(obs), rew, term, trunc, infos


# =============================================================================== gymnasium
class ResidualGymWrapper(gym.Wrapper):
    """The centralised gymnasium view with a joint unit action (N · d,).

    With ``augment=True`` and/or in passive mode the joint observation becomes the agents'
    learner blocks [o_i, (u^base_i), (T_i / T_max)] stacked in agent order. ``base``: as for
    :class:`ResidualParallelEnv`.
    """

    def __init__(
        self,
        env: gym.Env,
        mode: str = "residual",
        scale: float | None = None,
        augment: bool = False,
        tank_capacity: float | None = None,
        tank_initial: float | None = None,
        base: str = "paper",
        barrier: bool = False,
    ) -> None:
        super().__init__(env)
        inner = env.unwrapped
        cfg = inner.config
        self.n_agents, self.dim, self.size = cfg.n_agents, cfg.dim, inner.layout.size
        bound = action_bound(env.action_space)
        self.action_map = make_action_map(
            cfg, bound, mode, scale, augment, tank_capacity, tank_initial
        )
        self.controller = baseline_controller(cfg, inner.layout, bound, base, barrier)
        self.tanks = make_tanks(cfg, self.action_map)
        self.action_space = _unit_box((cfg.n_agents * cfg.dim,))
        per_agent = self.size + self.action_map.extra_obs(cfg.dim)
        self.observation_space = _learner_box(cfg.n_agents * per_agent)
        self._obs: Array | None = None

    def _wrap(self, obs: Array) -> Array:
        self._obs = np.asarray(obs, dtype=float).reshape(1, self.n_agents, self.size)
        amap = self.action_map
        if not (amap.augment or amap.mode == "passive"):
            return np.asarray(obs, dtype=np.float32)
        base = self.controller.batch(self._obs) if amap.augment else None
        frac = None if self.tanks is None else self.tanks.fraction
        return learner_obs(amap, self._obs, base, frac).reshape(-1)

    def _tank_info(self, info: dict[str, Any]) -> dict[str, Any]:
        if self.tanks is not None:
            info["tank"] = self.tanks.levels[0].copy()
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        if self.tanks is not None:
            self.tanks.reset()
        return self._wrap(obs), self._tank_info(info)

    def step(self, action: Array):
        if self._obs is None:
            raise RuntimeError("step() before reset()")
        a = np.asarray(action, dtype=float)
        if a.shape != (self.n_agents * self.dim,):
            raise ValueError(f"action must have shape ({self.n_agents * self.dim},), got {a.shape}")
        a = a.reshape(1, self.n_agents, self.dim)
        amap = self.action_map
        base = self.controller.batch(self._obs) if amap.mode in BASELINE_MODES else None
        xi = self._obs[..., self.controller.layout.velocity_error]
        force = compose_force(amap, base, a, self.tanks, xi).reshape(-1).astype(np.float32)
        obs, rew, term, trunc, info = self.env.step(force)
        return self._wrap(obs), rew, term, trunc, self._tank_info(info)


# =============================================================================== SB3 VecEnv
try:  # stable-baselines3 is an optional extra ("rl"); the other two forms do not need it
    from stable_baselines3.common.vec_env import VecEnvWrapper as _VecEnvWrapper
except ImportError:  # pragma: no cover - exercised only without the extra
    _VecEnvWrapper = object


class ResidualVecEnv(_VecEnvWrapper):  # type: ignore[misc, valid-type]
    """SB3 ``VecEnvWrapper`` around :class:`~formation_envs.vector.SharedPolicyVecEnv`.

    Sub-environment k = c · N + i is agent i of copy c; the baseline of all agents of all copies
    is one batched call on the ``(B, N, obs_size)`` view. With ``augment=True`` and/or in
    passive mode every observation, ``terminal_observation`` included, is the learner's
    [o_i, (u^base_i), (T_i / T_max)]; a finished copy's tanks are refilled after its terminal
    observation and its ``"tank"`` infos (the levels at the episode's end) are taken.
    ``base``: as for :class:`ResidualParallelEnv`.
    """

    def __init__(
        self,
        venv,
        mode: str = "residual",
        scale: float | None = None,
        augment: bool = False,
        tank_capacity: float | None = None,
        tank_initial: float | None = None,
        base: str = "paper",
        barrier: bool = False,
    ) -> None:
        cfg, layout = venv.get_attr("config")[0], venv.get_attr("layout")[0]
        self.n_agents = cfg.n_agents
        if venv.num_envs % self.n_agents:
            raise ValueError("ResidualVecEnv needs a SharedPolicyVecEnv (num_envs = B · N)")
        bound = action_bound(venv.action_space)
        self.action_map = make_action_map(
            cfg, bound, mode, scale, augment, tank_capacity, tank_initial
        )
        self.controller = baseline_controller(cfg, layout, bound, base, barrier)
        self.tanks = make_tanks(cfg, self.action_map, venv.num_envs // self.n_agents)
        self.dim, self.size = cfg.dim, layout.size
        super().__init__(
            venv,
            observation_space=_learner_box(layout.size + self.action_map.extra_obs(cfg.dim)),
            action_space=_unit_box((cfg.dim,)),
        )
        self._obs: Array | None = None

    def _copies(self, flat: Array) -> Array:
        return np.asarray(flat, dtype=float).reshape(-1, self.n_agents, flat.shape[-1])

    def _learner(self, obs: Array, tank_fraction: Array | None = None) -> Array:
        """Learner observations (B', N, ·) of raw ones (B', N, size)."""
        base = self.controller.batch(obs) if self.action_map.augment else None
        return learner_obs(self.action_map, obs, base, tank_fraction)

    def _wrap(self, obs: Array) -> Array:
        self._obs = self._copies(obs)
        amap = self.action_map
        if not (amap.augment or amap.mode == "passive"):
            return obs
        frac = None if self.tanks is None else self.tanks.fraction
        return self._learner(self._obs, frac).reshape(self.num_envs, -1)

    def reset(self) -> Array:
        if self.tanks is not None:
            self.tanks.reset()
        return self._wrap(self.venv.reset())

    def step_async(self, actions: Array) -> None:
        if self._obs is None:
            raise RuntimeError("step_async() before reset()")
        a = self._copies(np.asarray(actions, dtype=float))
        amap = self.action_map
        base = self.controller.batch(self._obs) if amap.mode in BASELINE_MODES else None
        xi = self._obs[..., self.controller.layout.velocity_error]
        force = compose_force(amap, base, a, self.tanks, xi).reshape(self.num_envs, self.dim)
        self.venv.step_async(force.astype(np.float32))

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        amap, n, tanks = self.action_map, self.n_agents, self.tanks
        if tanks is not None:
            for k, level in enumerate(tanks.levels.reshape(-1).tolist()):
                infos[k]["tank"] = level
        if (amap.augment or tanks is not None) and dones.any():
            done = np.flatnonzero(dones[::n])
            for c in done.tolist():  # finished copies: all their agents
                last = np.stack([infos[c * n + i]["terminal_observation"] for i in range(n)])
                # this copy's tanks at the episode's end
                frac = None if tanks is None else tanks.fraction[c : c + 1]
                full = self._learner(last[None].astype(float), frac)[0]
                for i in range(n):
                    infos[c * n + i]["terminal_observation"] = full[i]
            if tanks is not None:
                tanks.reset(done)
        return self._wrap(obs), rewards, dones, infos

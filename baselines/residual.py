"""Residual and pure-RL action maps, by composition around any env form (no SB3 subclassing).

The learner's action is a_i ∈ [−1, 1]^d per agent. The force applied to agent i is

* ``mode="residual"``: u_i = clip(u^base_i(o_i) + σ_res · a_i, −ū, ū), with u^base the paper's
  passivity controller (:class:`~baselines.PassivityController`) evaluated on the agent's own
  local observation o_i, σ_res the *residual scale* (N) and ū the action-space bound
  ``max_force`` (the clip only keeps the sum a valid action; the actuator itself may saturate
  lower, e.g. under the "saturated" condition, and does so inside the plant);
* ``mode="pure"``: u_i = σ_pure · a_i, no baseline, σ_pure the *pure scale* (N).

Default scales (:func:`default_scales`), in newtons, with ū_act the actuator limit (the
``force_limit`` of the "saturated"/"hard" conditions, else ``max_force``):

* σ_res = min(:data:`RESIDUAL_SCALE`, ū_act) = 1 N normally. Along the baseline's own episodes
  (nominal plant, random starts) |u^base_i| has median ≈ 0 (after convergence), 90th percentile
  ≲ 0.25 N and 99th percentile ≈ 1–3.5 N (the initial transients) on every task; print them
  with ``python scripts/rl_benchmark.py --force-stats``. The hard condition's actuator limit
  is 2 N. So σ_res = 1 N lets the correction be as large as the typical transient control
  action, and half the actuator limit, without letting an untrained policy overwhelm the
  baseline. A zero action reproduces the baseline exactly (its clipped
  form when ū clips).
* σ_pure = ū_act: the learner can command every force the actuator can produce.

Optional observation augmentation (``augment=True``): the learner sees [o_i, u^base_i] — the
agent's local observation with the baseline's force for it appended (d extra entries, N, before
any VecNormalize). This keeps the policy decentralised: u^base_i is a function of o_i.

Three forms over the same maths (:func:`compose_force`): :class:`ResidualParallelEnv` (PettingZoo
Parallel), :class:`ResidualGymWrapper` (the centralised ``gymnasium.make`` view) and
:class:`ResidualVecEnv` (an SB3 ``VecEnvWrapper`` around
:class:`~formation_envs.vector.SharedPolicyVecEnv`).
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pettingzoo.utils.wrappers import BaseParallelWrapper

from baselines.passivity import PassivityController

Array = np.ndarray

MODES: tuple[str, ...] = ("residual", "pure")
#: Default residual scale σ_res (N), capped at the actuator limit (module docstring).
RESIDUAL_SCALE = 1.0


# =============================================================================== the maths
@dataclass(frozen=True)
class ActionMap:
    """How a unit action a ∈ [−1, 1]^d becomes a force (see the module docstring).

    Args:
        mode: ``"residual"`` (u = clip(u^base + scale · a, ±bound)) or ``"pure"`` (u = scale · a).
        scale: σ_res or σ_pure in N (> 0).
        bound: ū, the action-space bound of the wrapped env (N).
        augment: append u^base_i to the learner's observation.
    """

    mode: str
    scale: float
    bound: float
    augment: bool = False

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        for name in ("scale", "bound"):
            v = getattr(self, name)
            if not (isinstance(v, int | float | np.floating) and np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0 (N), got {v!r}")
        if self.mode == "pure" and self.scale > self.bound * (1 + 1e-9):
            raise ValueError(
                f"pure scale {self.scale} N exceeds the force bound ±{self.bound} N: the actions "
                "would leave the action space; use a scale ≤ the bound"
            )
        if self.augment and self.mode == "pure":
            raise ValueError("augment=True adds the baseline force; it needs mode='residual'")

    def to_dict(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "scale": self.scale,
            "bound": self.bound,
            "augment": self.augment,
        }


def actuator_limit(config) -> float:
    """ū_act: the actuator's force limit L of the env's conditions (``force_limit``) if it has
    one, else the action-space bound ``max_force``."""
    cond = getattr(config, "conditions", None)
    limit = getattr(cond, "force_limit", None)
    bound = float(config.max_force)
    return bound if limit is None else min(float(limit), bound)


def default_scales(config) -> tuple[float, float]:
    """(σ_res, σ_pure) for an env config: (min(RESIDUAL_SCALE, ū_act), ū_act)."""
    limit = actuator_limit(config)
    return min(RESIDUAL_SCALE, limit), limit


def action_bound(space: spaces.Box) -> float:
    """ū: the (symmetric, uniform) bound of a force action space."""
    high = np.asarray(space.high, dtype=float)
    if not np.allclose(np.asarray(space.low, dtype=float), -high) or np.ptp(high) > 0:
        raise ValueError(f"expected a symmetric box [−ū, ū]^d force space, got {space}")
    return float(high.flat[0])


def make_action_map(
    config, bound: float, mode: str = "residual", scale: float | None = None, augment: bool = False
) -> ActionMap:
    """The :class:`ActionMap` of an env config and its force bound ū (the action space's),
    with the default scale unless ``scale`` is given."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if scale is None:
        res, pure = default_scales(config)
        scale = res if mode == "residual" else pure
    return ActionMap(mode, float(scale), float(bound), bool(augment))


def check_unit_action(action: Array, what: str = "action") -> Array:
    """Validate a learner action: finite and inside [−1, 1] (a ValueError names the entry)."""
    a = np.asarray(action, dtype=float)
    bad = ~np.isfinite(a)
    if bad.any():
        raise ValueError(f"{what} is not finite at index {tuple(np.argwhere(bad)[0])}")
    over = np.abs(a) > 1.0 + 1e-6
    if over.any():
        idx = tuple(np.argwhere(over)[0])
        raise ValueError(f"{what} = {a[idx]} at index {idx} is outside the unit box [−1, 1]")
    return a


def compose_force(amap: ActionMap, base: Array | None, action: Array) -> Array:
    """The applied force (..., N, d) from the baseline force and the unit action (batched)."""
    a = check_unit_action(action)
    if amap.mode == "pure":
        return amap.scale * a
    return np.clip(base + amap.scale * a, -amap.bound, amap.bound)


def controller_for(config, layout, bound: float) -> PassivityController:
    """The baseline for a config and layout, clipped to the force bound ū (every env form)."""
    n, d = config.n_agents, config.dim
    box = spaces.Box(-bound, bound, (d,), np.float32)
    source = SimpleNamespace(
        config=config,
        layout=layout,
        possible_agents=[f"agent_{i}" for i in range(n)],
        action_space=lambda agent: box,
    )
    return PassivityController(source, saturate=True)


def augment_obs(obs: Array, base: Array) -> Array:
    """[o_i, u^base_i] along the last axis, float32."""
    return np.concatenate([obs, base], axis=-1).astype(np.float32)


def _unit_box(shape: tuple[int, ...]) -> spaces.Box:
    return spaces.Box(-1.0, 1.0, shape, np.float32)


def _augmented_box(size: int, d: int, augment: bool) -> spaces.Box:
    return spaces.Box(-np.inf, np.inf, (size + (d if augment else 0),), np.float32)


# =============================================================================== PettingZoo
class ResidualParallelEnv(BaseParallelWrapper):
    """A PettingZoo Parallel env whose actions are unit actions a_i (module docstring).

    Args:
        env: a task's ``parallel_env(...)`` (or a wrapper of one).
        mode, scale, augment: see :func:`make_action_map`.
    """

    def __init__(
        self, env, mode: str = "residual", scale: float | None = None, augment: bool = False
    ) -> None:
        super().__init__(env)
        base = env.unwrapped
        cfg = base.config
        bound = action_bound(env.action_space(base.possible_agents[0]))
        self.action_map = make_action_map(cfg, bound, mode, scale, augment)
        self.controller = controller_for(cfg, base.layout, bound)
        act = _unit_box((cfg.dim,))
        obs = _augmented_box(base.layout.size, cfg.dim, augment)
        self.action_spaces = {a: act for a in base.possible_agents}
        self.observation_spaces = {a: obs for a in base.possible_agents}
        self._obs: dict[str, Array] = {}

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def _stack(self, obs: dict[str, Array]) -> tuple[list[str], Array]:
        names = list(obs)
        return names, np.stack([np.asarray(obs[a], dtype=float) for a in names])

    def _base(self, names: list[str], stacked: Array) -> Array:
        idx = [self.controller.agents.index(a) for a in names]
        ctrl = self.controller
        if len(names) == len(ctrl.agents) and idx == list(range(len(idx))):
            return ctrl.batch(stacked)
        return np.stack([ctrl(dict(zip(names, stacked, strict=True)))[a] for a in names])

    def _wrap_obs(self, obs: dict[str, Array]) -> dict[str, Array]:
        self._obs = obs
        if not self.action_map.augment or not obs:
            return obs
        names, stacked = self._stack(obs)
        full = augment_obs(stacked, self._base(names, stacked))
        return {a: full[k] for k, a in enumerate(names)}

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return self._wrap_obs(obs), infos

    def step(self, actions: dict[str, Array]):
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict agent -> action, got {type(actions)}")
        names = [a for a in self._obs if a in actions]
        missing = [a for a in self._obs if a not in actions]
        if missing:
            raise ValueError(f"actions must name every live agent: missing {missing}")
        act = np.stack([np.asarray(actions[a], dtype=float) for a in names])
        base = None
        if self.action_map.mode == "residual":
            base = self._base(names, self._stack({a: self._obs[a] for a in names})[1])
        force = compose_force(self.action_map, base, act)
        obs, rew, term, trunc, infos = self.env.step(
            {a: force[k].astype(np.float32) for k, a in enumerate(names)}
        )
        return self._wrap_obs(obs), rew, term, trunc, infos


# =============================================================================== gymnasium
class ResidualGymWrapper(gym.Wrapper):
    """The centralised gymnasium view with a joint unit action (N · d,) (module docstring).

    With ``augment=True`` the joint observation becomes the agents' [o_i, u^base_i] blocks
    stacked in agent order, ``(N · (obs_size + d),)``.
    """

    def __init__(
        self,
        env: gym.Env,
        mode: str = "residual",
        scale: float | None = None,
        augment: bool = False,
    ) -> None:
        super().__init__(env)
        base = env.unwrapped
        cfg = base.config
        self.n_agents, self.dim, self.size = cfg.n_agents, cfg.dim, base.layout.size
        bound = action_bound(env.action_space)
        self.action_map = make_action_map(cfg, bound, mode, scale, augment)
        self.controller = controller_for(cfg, base.layout, bound)
        self.action_space = _unit_box((cfg.n_agents * cfg.dim,))
        per_agent = self.size + (cfg.dim if augment else 0)
        self.observation_space = spaces.Box(
            -np.inf, np.inf, (cfg.n_agents * per_agent,), np.float32
        )
        self._obs: Array | None = None

    def _wrap(self, obs: Array) -> Array:
        self._obs = np.asarray(obs, dtype=float).reshape(self.n_agents, self.size)
        if not self.action_map.augment:
            return np.asarray(obs, dtype=np.float32)
        return augment_obs(self._obs, self.controller.batch(self._obs)).reshape(-1)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        return self._wrap(obs), info

    def step(self, action: Array):
        if self._obs is None:
            raise RuntimeError("step() before reset()")
        a = np.asarray(action, dtype=float)
        if a.shape != (self.n_agents * self.dim,):
            raise ValueError(f"action must have shape ({self.n_agents * self.dim},), got {a.shape}")
        a = a.reshape(self.n_agents, self.dim)
        base = self.controller.batch(self._obs) if self.action_map.mode == "residual" else None
        force = compose_force(self.action_map, base, a).reshape(-1).astype(np.float32)
        obs, rew, term, trunc, info = self.env.step(force)
        return self._wrap(obs), rew, term, trunc, info


# =============================================================================== SB3 VecEnv
try:  # stable-baselines3 is an optional extra ("rl"); the other two forms do not need it
    from stable_baselines3.common.vec_env import VecEnvWrapper as _VecEnvWrapper
except ImportError:  # pragma: no cover - exercised only without the extra
    _VecEnvWrapper = object


class ResidualVecEnv(_VecEnvWrapper):  # type: ignore[misc, valid-type]
    """SB3 ``VecEnvWrapper`` around :class:`~formation_envs.vector.SharedPolicyVecEnv`.

    Sub-environment k = c · N + i is agent i of copy c; the baseline of all agents of all copies
    is one batched call on the ``(B, N, obs_size)`` view. With ``augment=True`` every
    observation, ``terminal_observation`` included, gets u^base_i appended.
    """

    def __init__(
        self, venv, mode: str = "residual", scale: float | None = None, augment: bool = False
    ) -> None:
        cfg, layout = venv.get_attr("config")[0], venv.get_attr("layout")[0]
        self.n_agents = cfg.n_agents
        if venv.num_envs % self.n_agents:
            raise ValueError("ResidualVecEnv needs a SharedPolicyVecEnv (num_envs = B · N)")
        bound = action_bound(venv.action_space)
        self.action_map = make_action_map(cfg, bound, mode, scale, augment)
        self.controller = controller_for(cfg, layout, bound)
        self.dim, self.size = cfg.dim, layout.size
        super().__init__(
            venv,
            observation_space=_augmented_box(layout.size, cfg.dim, augment),
            action_space=_unit_box((cfg.dim,)),
        )
        self._obs: Array | None = None

    def _copies(self, flat: Array) -> Array:
        return np.asarray(flat, dtype=float).reshape(-1, self.n_agents, flat.shape[-1])

    def _wrap(self, obs: Array) -> Array:
        self._obs = self._copies(obs)
        if not self.action_map.augment:
            return obs
        return augment_obs(self._obs, self.controller.batch(self._obs)).reshape(self.num_envs, -1)

    def reset(self) -> Array:
        return self._wrap(self.venv.reset())

    def step_async(self, actions: Array) -> None:
        if self._obs is None:
            raise RuntimeError("step_async() before reset()")
        a = self._copies(np.asarray(actions, dtype=float))
        base = self.controller.batch(self._obs) if self.action_map.mode == "residual" else None
        force = compose_force(self.action_map, base, a).reshape(self.num_envs, self.dim)
        self.venv.step_async(force.astype(np.float32))

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        if self.action_map.augment and dones.any():
            n = self.n_agents
            for c in np.flatnonzero(dones[::n]).tolist():  # finished copies: all their agents
                last = np.stack([infos[c * n + i]["terminal_observation"] for i in range(n)])
                full = augment_obs(last, self.controller.batch(last))
                for i in range(n):
                    infos[c * n + i]["terminal_observation"] = full[i]
        return self._wrap(obs), rewards, dones, infos

"""Centralised gymnasium view of a task: the joint observation and the joint action.

``gymnasium.make("formation_envs/Distance-v0", **kwargs)`` takes the same keyword arguments as
``distance_v0.parallel_env`` and steps the same :class:`~formation_envs.engine.Engine`.

Observation: the agents' local observations stacked in agent order and flattened,
``(N · obs_size,)``. Action: the agents' forces stacked and flattened, ``(N · d,)``, same bounds
(``[−1, 1]`` with ``normalize_actions=True``).

``gym.make`` wraps it in gymnasium's ``TimeLimit`` at the env's own ``max_steps``
(:mod:`formation_envs.registration`), so ``gym.make(id, max_steps=1000)`` has 1000-step episodes.
Reward, termination, truncation (at ``max_steps``, handled by the env itself) and info keys are
those of the PettingZoo form, and so are the action rules: a NaN, inf, out-of-bounds or non-real
(complex, string, ``None``) entry raises ``ActionError`` naming its agent; ``step()`` before
``reset()`` raises ``ResetNeededError``, and so does ``step()`` after the episode ended
(terminated or truncated) until the next ``reset()``, as in the PettingZoo and vector forms
(gymnasium leaves that step undefined; its wrappers and vector envs never take it).

Realistic conditions (``conditions=``, ``force_limit=`` …, docs/conditions.md) act inside the
shared engine, as in the PettingZoo form. The action keeps its fixed size N · d: after an agent
fails, its entries are still validated against the action space but ignored (it applies no
force), and a removed agent's block of the observation is zeros. With saturation or a failure,
the info also holds ``applied_force`` (N, d) and ``alive`` (N,).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from formation_envs.config import make_config
from formation_envs.engine import (
    RESET_OPTIONS,
    Engine,
    SingleEngineView,
    as_action_array,
    check_reset_options,
    render_fps,
)
from formation_envs.errors import ActionError, ConfigError, ResetNeededError
from formation_envs.render import RenderMixin
from formation_envs.seeding import check_seed

Array = np.ndarray


class FormationGymEnv(SingleEngineView, RenderMixin, gym.Env):
    """A formation task as one centralised agent (see the module docstring)."""

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 20}

    def __init__(self, task: str, render_mode: str | None = None, **kwargs: Any) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, "
                f"got {render_mode!r}"
            )
        self.task = task
        self.config = make_config(task, **kwargs)
        self.metadata = {**self.metadata, "render_fps": render_fps(self.config.dt)}
        self.render_mode = render_mode
        self.engine = Engine(self.config, num_envs=1)
        self.layout = self.config.layout
        n, d = self.config.n_agents, self.config.dim
        self.observation_space = spaces.Box(-np.inf, np.inf, (n * self.layout.size,), np.float32)
        bound = self.config.action_bound
        self.action_space = spaces.Box(-bound, bound, (n * d,), np.float32)
        self._renderer = None
        self._ended = False  # the episode terminated or truncated: step() needs a reset()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=check_seed(seed))  # gymnasium's seeding takes Python ints only
        self.engine.rngs[0] = self.np_random  # one RNG: gymnasium's, seeded by reset(seed=)
        options = check_reset_options(options, RESET_OPTIONS)
        obs = self.engine.reset(initial_positions=options.get("initial_positions"))
        self._ended = False
        if self.render_mode == "human":
            self.render()
        return obs.reshape(-1), self._info(self.engine.infos())

    def step(self, action: Array):
        if self._ended:
            raise ResetNeededError(
                "step() after the episode ended (terminated or truncated); call reset() first"
            )
        n, d = self.config.n_agents, self.config.dim
        action = as_action_array(action, "action", (1, n, d))
        if action.shape != (n * d,):
            raise ActionError(f"action must have shape ({n * d},) (N·d forces), got {action.shape}")
        result = self.engine.step(action.reshape(1, n, d))
        terminated, truncated = bool(result.terminated[0]), bool(result.truncated[0])
        self._ended = terminated or truncated
        if self.render_mode == "human":
            self.render()
        return (
            result.observations[0].reshape(-1),
            float(result.rewards[0]),
            terminated,
            truncated,
            self._info(result.infos),
        )

    def _info(self, infos: dict[str, Array]) -> dict[str, Any]:
        out: dict[str, Any] = {k: float(v[0]) for k, v in infos.items()}
        cond = self.config.conditions
        if cond.saturates or cond.fails:
            out["applied_force"] = self.engine.applied_force[0].copy()
            out["alive"] = self.engine.alive[0].copy()
        return out

"""Staggered starts: the formation copies of a training env begin at spread episode phases.

All copies of a :class:`~formation_envs.vector.SharedPolicyVecEnv` reset together and every
episode lasts T = ``max_steps`` steps, so a PPO rollout shorter than an episode shows each
update only one phase of the episodes. :class:`StaggeredStarts` (``train.py --stagger``) spreads
them once, at reset: every copy runs one episode length of baseline steps (the paper's
controller u^base, clipped to ±ū), during which copy c of B is reset again at warm-up step
T − ⌊c · T / B⌋ (and any episode that ends on its own is reset as usual). The learner then
starts with copy c at step φ_c = ⌊c · T / B⌋ of its episode; episodes keep length T, so the
phases stay spread. Episodes begun in the warm-up are reported whole when they end (length T,
their full return). On by default with parameter sharing (``--no-stagger`` turns it off): 32
copies with rollouts of a quarter episode each train about 1.5× as fast as 8 copies with
whole-episode rollouts, with the same samples per PPO iteration, and with per-agent rewards
learn better on distance and about as well on bearing (docs/training_speed.md).
"""

from __future__ import annotations

import numpy as np

from formation_rl.baseline import baseline_controller

try:  # stable-baselines3 is an optional extra ("rl")
    from stable_baselines3.common.vec_env import VecEnvWrapper as _VecEnvWrapper
except ImportError:  # pragma: no cover - exercised only without the extra
    _VecEnvWrapper = object

Array = np.ndarray


def start_phases(num_copies: int, horizon: int) -> Array:
    """φ_c = ⌊c · T / B⌋: the episode step at which copy c starts learning."""
    return (np.arange(num_copies) * int(horizon)) // int(num_copies)


class StaggeredStarts(_VecEnvWrapper):  # type: ignore[misc, valid-type]
    """SB3 ``VecEnvWrapper`` of a :class:`~formation_envs.vector.SharedPolicyVecEnv` whose
    :meth:`reset` leaves copy c at episode step φ_c (module docstring); steps pass through.
    ``base``: the gains of the law that plays the first φ_c steps (``"paper"``/``"tuned"``,
    :func:`~formation_rl.baseline.base_gains`)."""

    def __init__(self, venv, base: str = "paper", barrier: bool = False) -> None:
        if not hasattr(venv, "engine") or not hasattr(venv, "num_copies"):
            raise TypeError("StaggeredStarts wraps a SharedPolicyVecEnv (it needs its engine)")
        super().__init__(venv)
        self.controller = baseline_controller(venv.config, venv.layout, base=base, barrier=barrier)
        self.phases = start_phases(venv.num_copies, venv.config.max_steps)

    def reset(self) -> Array:
        venv = self.venv
        venv.reset()
        engine, horizon = venv.engine, int(venv.config.max_steps)
        obs = np.asarray(engine.last_obs, dtype=float)
        returns = np.zeros(venv.num_copies)  # of the episodes in progress
        for t in range(horizon):
            res = engine.step(self.controller.batch(obs))
            returns += res.rewards
            cut = res.terminated | res.truncated | (horizon - self.phases == t + 1)
            if cut.any():
                engine.reset(indices=np.flatnonzero(cut))
                returns[cut] = 0.0
            obs = np.asarray(engine.last_obs, dtype=float)
        # the episodes in progress are reported whole when they end (length T, their full cost)
        venv.continue_episodes(returns, engine.steps.copy())
        return engine.last_obs.reshape(venv.num_envs, -1)

    def step_wait(self):
        return self.venv.step_wait()

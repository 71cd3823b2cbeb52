"""SB3's PPO with a leaner rollout collection: the same numbers, less Python per step.

:class:`FastPPO` is ``stable_baselines3.PPO`` with one method replaced,
:meth:`~FastPPO.collect_rollouts` (the documented extension point that sb3-contrib's
``RecurrentPPO`` and ``MaskablePPO`` also override). The update (``PPO.train``), the rollout
buffer, the saved model files and ``PPO.load`` are SB3's own. At each step of a rollout the
replacement

* samples a ~ N(μ(o), σ²) and evaluates V(o) and log π(a | o) with :func:`act`: the policy's
  own layers and global torch RNG, in the order SB3's ``ActorCriticPolicy.forward`` uses them,
  without building a ``torch.distributions.Normal`` (its argument checks and method dispatch
  cost more than the network at a batch of a few hundred observations);
* reads the infos of finished sub-environments only (the shared env reports ``"episode"``
  there and nowhere else; bootstrapping a time-limit end needs only those), instead of looping
  over every sub-environment in Python.

So a rollout is bit for bit SB3's, including the value V(o_T) bootstrapped at a time-limit end,
still evaluated one observation at a time as SB3 does (a batched evaluation would round
differently): tests/formation_rl/test_ppo.py compares the buffers and the trained parameters
with the installed SB3's, so a change in SB3's loop shows. Anything :func:`act` does not cover
(state-dependent exploration, squashed or non-Gaussian actions, a features extractor other than
``FlattenExtractor``) falls back to SB3's own ``collect_rollouts``.
"""

from __future__ import annotations

import math

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.distributions import DiagGaussianDistribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import FlattenExtractor, MlpExtractor
from stable_baselines3.common.vec_env import VecEnv

#: log √(2π), the constant of the Gaussian log-density (as torch's ``Normal.log_prob``)
_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))


def covers(policy: ActorCriticPolicy) -> bool:
    """Whether :func:`act` reproduces ``policy.forward`` exactly: a diagonal Gaussian without
    state-dependent exploration or squashing on a shared ``FlattenExtractor``."""
    return (
        type(policy.action_dist) is DiagGaussianDistribution
        and not policy.use_sde
        and not policy.squash_output
        and policy.share_features_extractor
        and type(policy.features_extractor) is FlattenExtractor
        and type(policy.mlp_extractor) is MlpExtractor
    )


def act(policy: ActorCriticPolicy, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """(a, V(o), log π(a | o)) for a batch of observations o, as ``policy(obs)`` gives them
    (call under ``torch.no_grad()``; needs :func:`covers`).

    a = μ + σ ⊙ ε with μ = action_net(π-latent), σ = exp(log_std), ε ~ N(0, I) from torch's
    global generator; log π = Σ_j [−(a_j − μ_j)² / (2σ_j²) − log σ_j − log √(2π)].
    """
    features = policy.extract_features(obs)  # SB3's preprocessing, then the extractor
    mlp = policy.mlp_extractor
    values = policy.value_net(mlp.value_net(features))
    mean = policy.action_net(mlp.policy_net(features))
    std = th.ones_like(mean) * policy.log_std.exp()
    noise = th.empty(mean.shape, dtype=mean.dtype, device=mean.device).normal_()
    actions = mean + noise * std
    log_density = -((actions - mean) ** 2) / (2 * std**2) - std.log() - _LOG_SQRT_2PI
    return actions, values, log_density.sum(dim=1)


class FastPPO(PPO):
    """``stable_baselines3.PPO`` with :meth:`collect_rollouts` replaced (module docstring)."""

    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        rollout_buffer: RolloutBuffer,
        n_rollout_steps: int,
    ) -> bool:
        """Fill ``rollout_buffer`` with ``n_rollout_steps`` steps of every sub-environment
        (SB3's contract: False if a callback stopped the rollout)."""
        if not (covers(self.policy) and isinstance(self.action_space, spaces.Box)):
            return super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps)
        assert self._last_obs is not None, "No previous observation was provided"
        policy = self.policy
        policy.set_training_mode(False)
        low, high = self.action_space.low, self.action_space.high
        rollout_buffer.reset()
        callback.on_rollout_start()
        n_steps = 0
        while n_steps < n_rollout_steps:
            with th.no_grad():
                obs_tensor = th.as_tensor(self._last_obs, device=self.device)
                actions, values, log_probs = act(policy, obs_tensor)
            actions = actions.cpu().numpy()
            clipped_actions = np.clip(actions, low, high)
            new_obs, rewards, dones, infos = env.step(clipped_actions)
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            finished = np.flatnonzero(dones).tolist()
            if finished:
                self._update_info_buffer([infos[k] for k in finished], np.ones(len(finished)))
                self._bootstrap_time_limits(rewards, infos, finished)
            n_steps += 1
            rollout_buffer.add(
                self._last_obs,  # type: ignore[arg-type]
                actions,
                rewards,
                self._last_episode_starts,  # type: ignore[arg-type]
                values,
                log_probs,
            )
            self._last_obs = new_obs  # type: ignore[assignment]
            self._last_episode_starts = dones
        with th.no_grad():
            values = policy.predict_values(th.as_tensor(new_obs, device=self.device))
        rollout_buffer.compute_returns_and_advantage(last_values=values, dones=dones)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def _bootstrap_time_limits(self, rewards: np.ndarray, infos: list, finished: list) -> None:
        """r_k += γ V(o_T) for sub-environments whose episode hit the time limit (SB3's rule,
        one observation at a time as SB3 evaluates it)."""
        for k in finished:
            info = infos[k]
            terminal = info.get("terminal_observation")
            if terminal is not None and info.get("TimeLimit.truncated", False):
                obs = self.policy.obs_to_tensor(terminal)[0]
                with th.no_grad():
                    rewards[k] += self.gamma * self.policy.predict_values(obs)[0]  # type: ignore[arg-type]

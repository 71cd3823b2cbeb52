"""SB3's PPO with a leaner rollout collection: SB3's numbers but for tanh's last bit, less
Python per step.

:class:`FastPPO` is ``stable_baselines3.PPO`` with one method replaced,
:meth:`~FastPPO.collect_rollouts` (the documented extension point that sb3-contrib's
``RecurrentPPO`` and ``MaskablePPO`` also override). The update (``PPO.train``), the rollout
buffer, the saved model files and ``PPO.load`` are SB3's own. Once per rollout the replacement
builds a :class:`Plan` of the policy (its layers as plain functions, the constants of the
Gaussian); at each step it

* samples a ~ N(μ(o), σ²) and evaluates V(o) and log π(a | o) with :func:`act`: the policy's
  own layers called as functions (``F.linear``, tanh, ``torch.relu``; any other module as it
  is) instead of through ``nn.Module.__call__``, SB3's preprocessing of a flat ``Box``
  observation (``obs.float()``; ``FlattenExtractor`` is the identity on a batch of vectors),
  torch's global RNG in the order ``ActorCriticPolicy.forward`` uses it, and no
  ``torch.distributions.Normal`` (its checks and dispatch cost more than the network at a few
  hundred observations); σ, −2σ² and log σ come from the plan, computed as SB3's
  ``ones_like(μ) · exp(log_std)`` at the batch's shape (``log_std`` is fixed during a rollout),
  and the elementwise tail (a = μ + σ ⊙ ε, log π) is numpy's float32 arithmetic on the tensors'
  own memory, the same operations in torch's order;
* computes tanh with numpy (:func:`host_tanh`, on the CPU): torch's float32 tanh takes about
  ten times as long, about a seventh of a rollout step's collection at train.py's defaults
  (``scripts/collection_benchmark.py --exact`` prints both); both are faithful (within one unit
  in the last place), and they round the last bit differently for about a third of the
  entries.
  ``FastPPO(exact_rollouts=True)`` keeps torch's tanh;
* runs it under ``torch.inference_mode()``: its outputs only become numpy arrays (a callback
  reading ``values`` or ``obs_tensor`` from the loop's locals gets inference tensors, which
  autograd cannot save for backward);
* writes the step into SB3's ``RolloutBuffer`` arrays itself with :func:`store` (the same
  casts as ``RolloutBuffer.add``, without its reshapes, copies and tensor clones);
* reads the infos of finished sub-environments only (the shared env reports ``"episode"``
  there and nowhere else; bootstrapping a time-limit end needs only those), instead of looping
  over every sub-environment in Python.

So with ``exact_rollouts=True`` a rollout is bit for bit SB3's, including the value V(o_T)
bootstrapped at a time-limit end (:func:`value`, the plan's value layers), still evaluated one
observation at a time as SB3 does (a batched evaluation would round differently); by default it
is bit for bit the rollout of SB3's loop with numpy's tanh in the policy during collection.
tests/formation_rl/test_ppo.py checks both against the installed SB3 (buffers and trained
parameters), so a change in SB3's loop shows. The update always recomputes log π and V with
torch's tanh, so its first probability ratios differ from 1 by up to about 10⁻⁶ instead of 0,
far inside PPO's clip range (0.2); the learning check of docs/training_speed.md ("The cap") found
no difference in learning. Anything :func:`act` does not cover (state-dependent exploration,
squashed or non-Gaussian actions, a features extractor other than ``FlattenExtractor``,
forward hooks on the policy's modules) falls back to SB3's own ``collect_rollouts``, and a
buffer other than SB3's ``RolloutBuffer`` of ``Box`` spaces to its own ``add``. The
environment's side of a step is :class:`formation_rl.normalize.FastVecNormalize`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.distributions import DiagGaussianDistribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import FlattenExtractor, MlpExtractor
from stable_baselines3.common.vec_env import VecEnv
from torch import nn
from torch.nn.modules import module as _module

#: log √(2π), the constant of the Gaussian log-density (as torch's ``Normal.log_prob``)
_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))

#: one layer of a network as a function x ↦ y
Layer = Callable[[th.Tensor], th.Tensor]


def _hooked(m: nn.Module) -> bool:
    """Whether calling ``m`` runs forward hooks (its own or global) besides ``m.forward``."""
    return bool(
        m._forward_hooks
        or m._forward_pre_hooks
        or _module._global_forward_hooks
        or _module._global_forward_pre_hooks
    )


def covers(policy: ActorCriticPolicy) -> bool:
    """Whether :func:`act` reproduces ``policy.forward`` exactly: a diagonal Gaussian without
    state-dependent exploration or squashing on a shared ``FlattenExtractor``, no forward hooks."""
    return (
        type(policy.action_dist) is DiagGaussianDistribution
        and not policy.use_sde
        and not policy.squash_output
        and policy.share_features_extractor
        and type(policy.features_extractor) is FlattenExtractor
        and type(policy.mlp_extractor) is MlpExtractor
        and not any(_hooked(m) for m in policy.modules())
    )


def host_tanh(x: th.Tensor) -> th.Tensor:
    """tanh(x) in place by numpy's tanh on a CPU tensor's own memory (its result, returned).

    numpy's float32 tanh is faithful (within one unit in the last place of the exact value),
    as torch's is, and about 10× as fast on a rollout's 128 × 64 batch on one core; the two
    round the last bit differently for about a third of the entries."""
    y = x.numpy()
    np.tanh(y, out=y)
    return x


def _layers(net: nn.Module, exact: bool = True) -> tuple[Layer, ...]:
    """``net``'s forward as plain functions: a ``Sequential``'s children in order (flattened),
    y = x Wᵀ + b for ``nn.Linear``, tanh / relu for ``nn.Tanh`` / ``nn.ReLU`` (tanh by
    :func:`host_tanh` unless ``exact``); any other module is called as it is. The functions
    hold the ``Parameter`` objects (updated in place)."""
    if type(net) is nn.Sequential:
        return tuple(f for child in net for f in _layers(child, exact))
    if type(net) is nn.Linear:
        weight, bias = net.weight, net.bias
        return (lambda x: F.linear(x, weight, bias),)
    if type(net) is nn.Tanh:
        return (th.tanh if exact else host_tanh,)
    if type(net) is nn.ReLU and not net.inplace:
        return (th.relu,)
    return (net,)


def _run(layers: tuple[Layer, ...], x: th.Tensor) -> th.Tensor:
    for layer in layers:
        x = layer(x)
    return x


@dataclass(frozen=True)
class Plan:
    """What :func:`act` runs for one policy and batch size n during one rollout.

    ``flat``: the features are ``obs.float()`` (SB3's preprocessing of a 1-D ``Box``, then a
    ``FlattenExtractor``); ``pi``: o ↦ μ (π-latent net, then ``action_net``); ``vf``: o ↦ V
    (value-latent net, then ``value_net``); ``sigma``, ``neg_two_var``, ``log_sigma``: σ, −2σ²
    and log σ of shape (n, d), with σ = 1 ⊙ exp(log_std) as SB3's distribution builds it;
    ``host``: the same three as numpy arrays when the policy is on the CPU (else None), for
    :func:`act`'s elementwise tail.
    """

    flat: bool
    pi: tuple[Layer, ...]
    vf: tuple[Layer, ...]
    sigma: th.Tensor
    neg_two_var: th.Tensor
    log_sigma: th.Tensor
    host: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None


def make_plan(policy: ActorCriticPolicy, n: int, exact: bool = True) -> Plan:
    """The :class:`Plan` of ``policy`` (needs :func:`covers`) for batches of ``n``
    observations; valid while ``log_std`` is unchanged (one rollout). ``exact=False``: tanh
    layers by :func:`host_tanh` on the CPU (else torch's, so that :func:`act` is
    ``policy.forward`` bit for bit)."""
    space = policy.observation_space
    mlp = policy.mlp_extractor
    log_std = policy.log_std
    with th.no_grad():
        ones = th.ones((n, *log_std.shape), dtype=log_std.dtype, device=log_std.device)
        sigma = ones * log_std.exp()  # SB3: th.ones_like(mean) * log_std.exp()
        neg_two_var = -(2 * sigma**2)
        log_sigma = sigma.log()
    host = None
    if sigma.device.type == "cpu":
        host = (sigma.numpy(), neg_two_var.numpy(), log_sigma.numpy())
    exact = exact or host is None
    return Plan(
        flat=isinstance(space, spaces.Box) and len(space.shape) == 1,
        pi=_layers(mlp.policy_net, exact) + _layers(policy.action_net, exact),
        vf=_layers(mlp.value_net, exact) + _layers(policy.value_net, exact),
        sigma=sigma,
        neg_two_var=neg_two_var,
        log_sigma=log_sigma,
        host=host,
    )


def _features(policy: ActorCriticPolicy, obs: th.Tensor, plan: Plan) -> th.Tensor:
    """SB3's ``extract_features``: ``obs.float()`` for a batch of flat observations."""
    return obs.float() if plan.flat and obs.dim() == 2 else policy.extract_features(obs)


def act(
    policy: ActorCriticPolicy, obs: th.Tensor, plan: Plan | None = None
) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """(a, V(o), log π(a | o)) for a batch of observations o, as ``policy(obs)`` gives them
    (call under ``torch.no_grad()`` or ``torch.inference_mode()``; needs :func:`covers`;
    ``plan``: :func:`make_plan` of this batch size, else built here).

    a = μ + σ ⊙ ε with μ = action_net(π-latent), σ = exp(log_std), ε ~ N(0, I) from torch's
    global generator; log π = Σ_j [(a_j − μ_j)² / (−2σ_j²) − log σ_j − log √(2π)] (the sign
    moved into the constant: x / (−y) = −(x / y) exactly).
    """
    if plan is None or plan.sigma.shape[0] != obs.shape[0]:
        plan = make_plan(policy, obs.shape[0])
    features = _features(policy, obs, plan)
    values = _run(plan.vf, features)
    mean = _run(plan.pi, features)
    noise = th.empty(mean.shape, dtype=mean.dtype, device=mean.device).normal_()
    if plan.host is not None:  # the policy is on the CPU
        # the elementwise tail in numpy on the tensors' own memory: the same IEEE operations
        # in the same order and dtype as the torch lines below, with less dispatch per call
        sigma, neg_two_var, log_sigma = plan.host
        mu = mean.numpy()
        a = np.multiply(noise.numpy(), sigma, out=noise.numpy())
        a += mu
        density = np.subtract(a, mu)
        np.square(density, out=density)
        density /= neg_two_var
        density -= log_sigma
        density -= _LOG_SQRT_2PI
        return noise, values, th.from_numpy(density).sum(dim=1)
    actions = noise.mul_(plan.sigma).add_(mean)
    log_density = (actions - mean).pow_(2).div_(plan.neg_two_var)
    log_density.sub_(plan.log_sigma).sub_(_LOG_SQRT_2PI)
    return actions, values, log_density.sum(dim=1)


def value(policy: ActorCriticPolicy, obs: th.Tensor, plan: Plan) -> th.Tensor:
    """V(o), as ``policy.predict_values(obs)`` gives it (needs :func:`covers`)."""
    return _run(plan.vf, _features(policy, obs, plan))


def fits(buffer: RolloutBuffer) -> bool:
    """Whether :func:`store` is ``buffer.add``: SB3's own ``RolloutBuffer`` of ``Box`` spaces."""
    return (
        type(buffer) is RolloutBuffer
        and isinstance(buffer.observation_space, spaces.Box)
        and isinstance(buffer.action_space, spaces.Box)
    )


def store(
    buffer: RolloutBuffer,
    obs: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    episode_starts: np.ndarray,
    values: th.Tensor,
    log_probs: th.Tensor,
) -> None:
    """``buffer.add(obs, actions, rewards, episode_starts, values, log_probs)`` (needs
    :func:`fits`): row ``pos`` of each array, cast to its dtype, then pos += 1 (full at the
    end)."""
    pos = buffer.pos
    buffer.observations[pos] = obs
    buffer.actions[pos] = actions.reshape((buffer.n_envs, buffer.action_dim))
    buffer.rewards[pos] = rewards
    buffer.episode_starts[pos] = episode_starts
    buffer.values[pos] = values.cpu().numpy().reshape(-1)
    buffer.log_probs[pos] = log_probs.cpu().numpy()
    buffer.pos = pos + 1
    if buffer.pos == buffer.buffer_size:
        buffer.full = True


class FastPPO(PPO):
    """``stable_baselines3.PPO`` with :meth:`collect_rollouts` replaced (module docstring).

    ``exact_rollouts``: the rollout's tanh layers by torch, so that a rollout is SB3's bit for
    bit; by default (False) by :func:`host_tanh` on the CPU. The update is SB3's either way.
    """

    def __init__(self, *args: Any, exact_rollouts: bool = False, **kwargs: Any) -> None:
        self.exact_rollouts = bool(exact_rollouts)
        super().__init__(*args, **kwargs)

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
        plan = make_plan(policy, env.num_envs, self.exact_rollouts)
        add = partial(store, rollout_buffer) if fits(rollout_buffer) else rollout_buffer.add
        n_steps = 0
        while n_steps < n_rollout_steps:
            with th.inference_mode():
                obs_tensor = th.as_tensor(self._last_obs, device=self.device)
                actions, values, log_probs = act(policy, obs_tensor, plan)
            actions = actions.cpu().numpy()
            # np.clip(actions, low, high) (the same values, NaN included) with less dispatch
            clipped_actions = np.minimum(np.maximum(actions, low), high)
            new_obs, rewards, dones, infos = env.step(clipped_actions)
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            finished = np.flatnonzero(dones).tolist()
            if finished:
                self._update_info_buffer([infos[k] for k in finished], np.ones(len(finished)))
                self._bootstrap_time_limits(rewards, infos, finished, plan)
            n_steps += 1
            add(
                self._last_obs,  # type: ignore[arg-type]
                actions,
                rewards,
                self._last_episode_starts,  # type: ignore[arg-type]
                values,
                log_probs,
            )
            self._last_obs = new_obs  # type: ignore[assignment]
            self._last_episode_starts = dones
        with th.inference_mode():  # V(o_n) by the plan's value layers, as each step's V(o)
            values = value(policy, th.as_tensor(new_obs, device=self.device), plan)
        rollout_buffer.compute_returns_and_advantage(last_values=values, dones=dones)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def _bootstrap_time_limits(
        self, rewards: np.ndarray, infos: list, finished: list, plan: Plan
    ) -> None:
        """r_k += γ V(o_T) for sub-environments whose episode hit the time limit (SB3's rule,
        one observation at a time as SB3 evaluates it)."""
        shape = self.observation_space.shape
        with th.inference_mode():
            for k in finished:
                info = infos[k]
                terminal = info.get("terminal_observation")
                if terminal is None or not info.get("TimeLimit.truncated", False):
                    continue
                if plan.flat and type(terminal) is np.ndarray and terminal.shape == shape:
                    # obs_to_tensor's result for one flat observation, without its checks
                    obs = th.as_tensor(terminal.reshape(1, -1), device=self.device)
                else:
                    obs = self.policy.obs_to_tensor(terminal)[0]
                rewards[k] += self.gamma * value(self.policy, obs, plan)[0]  # type: ignore[arg-type]

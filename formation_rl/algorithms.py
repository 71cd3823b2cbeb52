"""The algorithm registry: every SB3 algorithm ``train.py`` can use, as one entry each.

An :class:`Algorithm` names its stable-baselines3 class, its default hyperparameters (the
``--hp`` keys it accepts), its policy kwargs (network ``net_arch``; ``log_std_init``, the initial
log standard deviation of a Gaussian policy, for stochastic policies) and whether it is
off-policy (a replay buffer, saved with each checkpoint, whose ``buffer_size`` is capped at the
run's budget). Every ``--hp`` value is checked against :data:`HP_RULES` before any work is done.
Adding an algorithm is one entry in :data:`ALGORITHMS`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

NET_ARCH = [64, 64]


def _rollout_defaults(
    hp: dict[str, Any], rollout_steps: int, per_step: int, timesteps: int
) -> None:
    """PPO's ``None`` defaults: n_steps = ``rollout_steps`` per sub-env and rollout (one episode
    T when the copies start together, as a shorter rollout would show each update only one
    phase of the episodes; fewer with staggered copies, TrainConfig.rollout_steps), but no
    longer than the budget needs (a run of ``timesteps`` < rollout_steps · per_step collects
    ⌈timesteps / per_step⌉ steps per sub-env); batch_size = a tenth of a rollout
    (n_steps · per_step), at least 64 and at most the rollout, raised to the next divisor of the
    rollout."""
    if hp["n_steps"] is None:
        hp["n_steps"] = max(2, min(int(rollout_steps), -(-int(timesteps) // int(per_step))))
    if hp["batch_size"] is None:
        rollout = hp["n_steps"] * per_step
        batch = min(rollout, max(64, rollout // 10))
        while rollout % batch:  # whole minibatches (SB3 warns otherwise): the next divisor
            batch += 1
        hp["batch_size"] = batch


@dataclass(frozen=True)
class Algorithm:
    """One registry entry.

    Args:
        sb3_class: the class name in ``stable_baselines3`` (``"PPO"``, ``"SAC"``, …).
        defaults: default hyperparameters (the accepted ``--hp`` keys besides the policy's).
        policy_kwargs: default policy kwargs (also overridable with ``--hp``).
        off_policy: has a replay buffer (saved with checkpoints, capped at the budget).
        fill_defaults: resolves ``None`` defaults from (hp, steps per sub-env and rollout,
            transitions per step, budget in transitions).
    """

    sb3_class: str
    defaults: dict[str, Any]
    policy_kwargs: dict[str, Any]
    off_policy: bool
    fill_defaults: Callable[[dict[str, Any], int, int, int], None] | None = field(default=None)

    @property
    def hp_keys(self) -> list[str]:
        return sorted(self.defaults) + sorted(self.policy_kwargs)


#: What SAC and TD3 share (train_freq 1: one vec-step, n_envs · N transitions, per update).
_OFF_POLICY: dict[str, Any] = {
    "learning_rate": 3e-4,
    "buffer_size": 300_000,
    "learning_starts": 5_000,
    "batch_size": 256,
    "tau": 0.005,
    "gamma": 0.99,
    "train_freq": 1,
    "gradient_steps": 2,
}

ALGORITHMS: dict[str, Algorithm] = {
    "ppo": Algorithm(
        sb3_class="PPO",
        defaults={
            "n_steps": None,  # None → TrainConfig.rollout_steps per sub-env (_rollout_defaults)
            "batch_size": None,  # None → a tenth of a rollout (n_steps · n_envs · N)
            "n_epochs": 5,
            "learning_rate": 3e-4,
            "gamma": 0.99,
            "gae_lambda": 0.95,
            "clip_range": 0.2,
            "ent_coef": 0.0,
            "max_grad_norm": 0.5,
        },
        policy_kwargs={"net_arch": NET_ARCH, "log_std_init": -1.0},
        off_policy=False,
        fill_defaults=_rollout_defaults,
    ),
    "sac": Algorithm(
        sb3_class="SAC",
        defaults={
            **_OFF_POLICY,
        },
        policy_kwargs={"net_arch": NET_ARCH, "log_std_init": -3.0},
        off_policy=True,
    ),
    "td3": Algorithm(
        sb3_class="TD3",
        defaults={
            **_OFF_POLICY,
            "policy_delay": 2,
            "target_policy_noise": 0.2,
            "target_noise_clip": 0.5,
            # σ of the Gaussian exploration noise on the unit action (NormalActionNoise)
            "action_noise": 0.1,
        },
        policy_kwargs={"net_arch": NET_ARCH},  # deterministic policy: no log_std_init
        off_policy=True,
    ),
}
ALGOS: tuple[str, ...] = tuple(ALGORITHMS)


@dataclass(frozen=True)
class Rule:
    """What a hyperparameter value may be: an ``int`` or a ``float`` in [low, high] (an open
    end when ``open_low``/``open_high``), ``None`` if ``none_ok``; ``"layers"``: a list of
    positive ints."""

    kind: str
    low: float = -math.inf
    high: float = math.inf
    open_low: bool = False
    open_high: bool = False
    none_ok: bool = False

    def describe(self) -> str:
        if self.kind == "layers":
            return "a list of positive integers (layer widths), e.g. [64, 64]"
        what = "an integer" if self.kind == "int" else "a number"
        lo = "(" if self.open_low else "["
        hi = ")" if self.open_high or self.high == math.inf else "]"
        rng = f" in {lo}{self.low:g}, {self.high:g}{hi}" if self.low > -math.inf else ""
        return what + rng + (" or null (the default rule)" if self.none_ok else "")

    def accepts(self, v: Any) -> bool:
        if v is None:
            return self.none_ok
        if self.kind == "layers":
            return (
                isinstance(v, list)
                and len(v) > 0
                and all(isinstance(w, int) and not isinstance(w, bool) and w > 0 for w in v)
            )
        types = (int,) if self.kind == "int" else (int, float)
        if isinstance(v, bool) or not isinstance(v, types) or not math.isfinite(v):
            return False
        above = v > self.low if self.open_low else v >= self.low
        below = v < self.high if self.open_high else v <= self.high
        return above and below


_POS = Rule("float", 0.0, open_low=True)
_UNIT = Rule("float", 0.0, 1.0, open_low=True)
HP_RULES: dict[str, Rule] = {
    "n_steps": Rule("int", 2, none_ok=True),
    "batch_size": Rule("int", 2, none_ok=True),  # SB3 needs > 1 (normalised minibatches)
    "n_epochs": Rule("int", 1),
    "learning_rate": _POS,
    "gamma": _UNIT,
    "gae_lambda": Rule("float", 0.0, 1.0),
    "clip_range": _POS,
    "ent_coef": Rule("float", 0.0),
    "max_grad_norm": _POS,
    "buffer_size": Rule("int", 1),
    "learning_starts": Rule("int", 0),
    "tau": _UNIT,
    "train_freq": Rule("int", 1),
    "gradient_steps": Rule("int", 1),
    "policy_delay": Rule("int", 1),
    "target_policy_noise": Rule("float", 0.0),
    "target_noise_clip": Rule("float", 0.0),
    "action_noise": Rule("float", 0.0),
    "net_arch": Rule("layers"),
    "log_std_init": Rule("float"),
}


def get_algorithm(name: str) -> Algorithm:
    """The registry entry of ``name`` (ValueError naming the choices)."""
    if name not in ALGORITHMS:
        raise ValueError(f"--algo must be one of {ALGOS}, got {name!r}")
    return ALGORITHMS[name]


def check_hparams(algo: str, hparams: dict[str, Any]) -> None:
    """ValueError naming the first unknown ``--hp`` key or invalid value for ``algo``."""
    entry = get_algorithm(algo)
    unknown = set(hparams) - set(entry.defaults) - set(entry.policy_kwargs)
    if unknown:
        raise ValueError(
            f"unknown --hp keys {sorted(unknown)} for {algo}; allowed: {entry.hp_keys}"
        )
    for key, value in hparams.items():
        rule = HP_RULES[key]
        if not rule.accepts(value):
            raise ValueError(f"--hp {key} must be {rule.describe()}, got {value!r}")


def algo_class(name: str):
    """The stable-baselines3 class that trains and loads registry entry ``name``.

    Its ``load`` reads every model.zip of the algorithm, a subclass's too: SB3 records no
    algorithm class there, and a data key the class does not know (a subclass's constructor
    option) becomes an unused attribute."""
    import stable_baselines3

    return getattr(stable_baselines3, get_algorithm(name).sb3_class)


def resolve_hparams(
    algo: str, hparams: dict[str, Any], *, rollout_steps: int, per_step: int, timesteps: int
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The effective (algorithm kwargs, policy kwargs): the entry's defaults updated by
    ``hparams``, ``None`` defaults resolved, an off-policy buffer capped at ``timesteps``."""
    entry = get_algorithm(algo)
    hp = {**entry.defaults, **hparams}
    if entry.fill_defaults is not None:
        entry.fill_defaults(hp, rollout_steps, per_step, timesteps)
    policy_kwargs = {k: hp.pop(k, v) for k, v in entry.policy_kwargs.items()}
    if entry.off_policy:
        hp["buffer_size"] = min(int(hp["buffer_size"]), timesteps)
    return hp, policy_kwargs


def model_kwargs(hp: dict[str, Any], action_dim: int) -> dict[str, Any]:
    """SB3 constructor kwargs from resolved hyperparameters: ``action_noise`` σ becomes a
    ``NormalActionNoise`` on the unit action (σ = 0: none)."""
    kw = dict(hp)
    sigma = kw.pop("action_noise", None)
    if sigma:
        import numpy as np
        from stable_baselines3.common.noise import NormalActionNoise

        kw["action_noise"] = NormalActionNoise(np.zeros(action_dim), np.full(action_dim, sigma))
    return kw


def zero_action_output(model) -> None:
    """Zero the weights and bias of the last linear layer of ``model``'s action output (SB3's
    on-policy ``policy.action_net``, the off-policy ``policy.actor.mu`` and its target), so its
    mean (deterministic) action is exactly a = 0 in every state: an untrained residual is
    u^base. The rest of the network keeps SB3's initialisation, so gradients still reach that
    layer; a Gaussian policy's ``log_std`` is unchanged."""
    import torch

    policy = model.policy
    if hasattr(policy, "action_net"):
        heads = [policy.action_net]
    else:
        heads = [
            getattr(policy, name).mu for name in ("actor", "actor_target") if hasattr(policy, name)
        ]
    for head in heads:
        layers = [m for m in head.modules() if isinstance(m, torch.nn.Linear)]
        if not layers:
            raise TypeError(f"{type(model).__name__}'s action output has no linear layer")
        with torch.no_grad():
            layers[-1].weight.zero_()
            layers[-1].bias.zero_()

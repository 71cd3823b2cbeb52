"""Seeded episodes of a policy on PettingZoo envs, stepped in lockstep.

A *policy* is a callable ``observations dict → actions dict`` (PettingZoo style). If it also has
a ``batch(obs (B, N, size)) → (B, N, d)`` method (as :class:`~baselines.PassivityController`
does), the observations of all running episodes are stacked and it is called once per step
(while every agent is live; after an agent has left ``env.agents`` the policy is called per
episode on the live agents' observations).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

Array = np.ndarray
Policy = Callable[[dict[str, Array]], dict[str, Array]]


@dataclass
class Trace:
    """One episode. ``info[key]`` has T + 1 samples (index 0: after reset), rewards T."""

    dt: float
    seed: int | None
    rewards: list[float] = field(default_factory=list)
    info: dict[str, list[float]] = field(default_factory=dict)
    positions: list[Array] = field(default_factory=list)
    velocities: list[Array] = field(default_factory=list)
    terminated: bool = False
    truncated: bool = False

    @property
    def steps(self) -> int:
        return len(self.rewards)

    @property
    def times(self) -> Array:
        """t_k = k·dt for the T + 1 samples."""
        return self.dt * np.arange(self.steps + 1)

    def series(self, key: str) -> Array:
        """An info quantity over time, ``(T + 1,)``."""
        return np.asarray(self.info[key], dtype=float)

    def _record(self, info: dict[str, Any], env, record_states: bool) -> None:
        for key, value in info.items():
            if np.isscalar(value):
                self.info.setdefault(key, []).append(float(value))
        if record_states:
            base = env.unwrapped
            self.positions.append(base.positions)
            self.velocities.append(base.velocities)


def _first(d: dict[str, Any], default: Any) -> Any:
    return next(iter(d.values())) if d else default


def rollout(
    envs: Sequence[Any],
    policy: Policy,
    seeds: Sequence[int | None],
    *,
    record_states: bool = False,
    progress: Any = None,
    options: Sequence[dict | None] | None = None,
) -> list[Trace]:
    """Run one episode per env (``reset(seed=seeds[k], options=options[k])``) until all end.

    ``record_states`` also stores the true positions and velocities (for plots).
    ``progress``: an optional tqdm bar, advanced once per lockstep step.
    """
    if len(envs) != len(seeds):
        raise ValueError(f"need one seed per env, got {len(seeds)} seeds for {len(envs)} envs")
    options = [None] * len(envs) if options is None else list(options)
    if len(options) != len(envs):
        raise ValueError(f"need one options entry per env, got {len(options)} for {len(envs)}")
    traces, obs = [], []
    for env, seed, opt in zip(envs, seeds, options, strict=True):
        o, infos = env.reset(seed=seed, options=opt)
        tr = Trace(dt=float(env.unwrapped.config.dt), seed=seed)
        tr._record(_first(infos, {}), env, record_states)
        traces.append(tr)
        obs.append(o)
    active = [k for k, env in enumerate(envs) if env.agents]
    batch = getattr(policy, "batch", None)
    while active:
        agents = list(envs[active[0]].possible_agents)
        full = all(list(envs[k].agents) == agents for k in active)
        if batch is not None and full:
            stacked = np.stack([np.stack([obs[k][a] for a in agents]) for k in active])
            forces = np.asarray(batch(stacked), dtype=np.float32)
            actions = [dict(zip(agents, forces[j], strict=True)) for j in range(len(active))]
        else:  # some agents have left (e.g. failed and removed): act for the live ones only
            actions = [policy({a: obs[k][a] for a in envs[k].agents}) for k in active]
        still = []
        for k, act in zip(active, actions, strict=True):
            env, tr = envs[k], traces[k]
            o, rewards, terms, truncs, infos = env.step(act)
            obs[k] = o
            tr.rewards.append(float(_first(rewards, 0.0)))
            tr._record(_first(infos, {}), env, record_states)
            tr.terminated = bool(any(terms.values()))
            tr.truncated = bool(any(truncs.values())) and not tr.terminated
            if env.agents:
                still.append(k)
        active = still
        if progress is not None:
            progress.update(1)
    return traces

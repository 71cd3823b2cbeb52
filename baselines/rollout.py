"""Seeded episodes of any policy, all stepped at once in one batched :class:`~formation_envs.
engine.Engine` (the episode logic behind every env form), recorded as :class:`Trace` objects.

Copy c of the engine plays the episode ``reset(seed=seeds[c])``: the same numbers as a
PettingZoo env reset with that seed and driven by the same policy. There is no auto-reset: a
copy that has terminated (collision, non-finite state) or been truncated stops counting (its
later steps are not recorded and it is given zero force), while the others run on. Example::

    env = formation_envs.distance_v0.parallel_env(conditions="hard")
    traces = rollout(env, PassivityController(env, saturate=True), seeds=range(32))
    metrics = [baselines.metrics.episode_metrics(t) for t in traces]

**Policy protocol** (:class:`BatchPolicy`)::

    forces = policy(obs)          # obs (B, N, obs_size) float32 → forces (B, N, d)
    policy.reset(indices)         # optional: copies ``indices`` (int array) start an episode
    policy.bind(engine)           # optional: called once per engine, before its first reset

* ``obs`` holds every copy and every agent (row c is copy c, for every call), also copies whose
  episode has ended and agents that have failed (a removed agent observes zeros); the forces
  of finished copies and of removed agents are replaced by zeros before the step, so a policy
  need not know about either.
* The forces are rounded to float32, the action dtype of every env form, and must lie in the
  action space (``±config.max_force``, or the condition's force limit): the engine raises
  ``ValueError`` otherwise, nothing is clipped here.
* ``reset`` lets a stateful policy (e.g. one keeping an energy tank per agent) clear the state
  of the copies that start a new episode; ``bind`` gives it the engine, for what it needs beyond
  observations: ``engine.config`` (dt, masses, bounds), ``engine.alive`` (B, N),
  ``engine.applied_force`` (the force the actuators applied in the last step, after saturation
  and failure). The engine's ground truth (``engine.sim``) is readable too, but a policy that
  reads it is no longer distributed; treat the engine as read-only.
* An object whose ``__call__`` takes PettingZoo observation dicts but which has a batched
  ``batch(obs) → forces`` method (:class:`~baselines.PassivityController`, a trained run's
  policy) is driven through ``batch`` (:func:`as_batch_policy`), its ``reset``/``bind`` used if
  present. A trained run's policy must therefore offer ``batch`` returning *forces* (the
  baseline already added in residual mode, its normalisation applied, deterministic actions).
  A plain PettingZoo-style callable ``obs dict → action dict`` is accepted when wrapped in
  :class:`DictPolicy` (one call per copy and step: slow, for quick experiments).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from formation_envs.config import EnvConfig
from formation_envs.engine import Engine

Array = np.ndarray
#: A PettingZoo-style policy: observations dict → actions dict (live agents only).
DictPolicyFn = Callable[[dict[str, Array]], dict[str, Array]]


@runtime_checkable
class BatchPolicy(Protocol):
    """``forces (B, N, d) = policy(obs (B, N, obs_size))``; optional ``reset``/``bind`` hooks
    (module docstring)."""

    def __call__(self, obs: Array) -> Array: ...


@dataclass
class Trace:
    """One episode. ``info[key]`` has T + 1 samples (index 0: after reset), ``rewards`` T;
    ``positions``/``velocities`` (T + 1, N, d) when recorded (true q and q̇)."""

    dt: float
    seed: int | None
    rewards: Sequence[float] = field(default_factory=list)
    info: dict[str, Sequence[float]] = field(default_factory=dict)
    positions: Sequence[Array] = field(default_factory=list)
    velocities: Sequence[Array] = field(default_factory=list)
    terminated: bool = False
    truncated: bool = False
    #: the task's configuration (conditions: the success tolerance of baselines.metrics)
    config: EnvConfig | None = field(default=None, repr=False, compare=False)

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


# ------------------------------------------------------------------------------ policies
class _BatchMethod:
    """Drive an object through its ``batch`` method, forwarding its optional hooks."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy

    def __call__(self, obs: Array) -> Array:
        return self.policy.batch(obs)

    def reset(self, indices: Array) -> None:
        hook = getattr(self.policy, "reset", None)
        if hook is not None:
            hook(indices)

    def bind(self, engine: Engine) -> None:
        hook = getattr(self.policy, "bind", None)
        if hook is not None:
            hook(engine)


class DictPolicy:
    """A PettingZoo-style policy (``obs dict → action dict``) as a :class:`BatchPolicy`.

    Each copy's live agents (``agent_i`` not removed by a failure) are passed, as the
    PettingZoo env would; one call per copy and step.
    """

    def __init__(self, fn: DictPolicyFn) -> None:
        if not callable(fn):
            raise ValueError(f"DictPolicy needs a callable obs dict → action dict, got {fn!r}")
        self.fn = fn
        self.engine: Engine | None = None

    def bind(self, engine: Engine) -> None:
        self.engine = engine

    def __call__(self, obs: Array) -> Array:
        if self.engine is None:
            raise RuntimeError("DictPolicy.bind(engine) must be called before the first step")
        cfg = self.engine.config
        removes = cfg.conditions.failure is not None and cfg.conditions.failure.mode == "removed"
        alive = self.engine.alive if removes else np.ones(obs.shape[:2], dtype=bool)
        names = [f"agent_{i}" for i in range(cfg.n_agents)]
        forces = np.zeros((*obs.shape[:2], cfg.dim), dtype=np.float32)
        for c in range(obs.shape[0]):  # the PettingZoo API is per env: one call per copy
            live = np.flatnonzero(alive[c])
            actions = self.fn({names[i]: obs[c, i] for i in live})
            if not isinstance(actions, dict):
                raise ValueError(f"a DictPolicy must return a dict, got {type(actions).__name__}")
            for i in live:
                u = np.asarray(actions.get(names[i], ()), dtype=np.float32)
                if u.shape != (cfg.dim,):
                    raise ValueError(
                        f"the policy's action for {names[i]} must have shape ({cfg.dim},), "
                        f"got {u.shape}" + ("" if names[i] in actions else " (missing)")
                    )
                forces[c, i] = u
        return forces


def as_batch_policy(policy: Any) -> BatchPolicy:
    """``policy`` as a :class:`BatchPolicy`: its ``batch`` method if it has one, else itself."""
    if hasattr(policy, "batch"):
        return _BatchMethod(policy)
    if not callable(policy):
        raise ValueError(
            f"policy must be callable obs (B, N, size) → forces (B, N, d) or have a batch "
            f"method, got {type(policy).__name__}"
        )
    return policy


def config_of(source: Any) -> EnvConfig:
    """The :class:`~formation_envs.config.EnvConfig` of an env (any form) or a config."""
    if isinstance(source, EnvConfig):
        return source
    config = getattr(getattr(source, "unwrapped", source), "config", None)
    if not isinstance(config, EnvConfig):
        raise ValueError(
            f"rollout needs a formation env or an EnvConfig, got {type(source).__name__}"
        )
    return config


# ------------------------------------------------------------------------------ rollout
def rollout(
    source: Any,
    policy: Any,
    seeds: Sequence[int | None],
    *,
    record_states: bool = False,
    initial_positions: Array | None = None,
    max_batch: int | None = None,
    progress: Any = None,
) -> list[Trace]:
    """One episode per seed of ``policy`` on the task of ``source`` (an env or an EnvConfig).

    Episodes are run ``max_batch`` at a time (default: all) in one engine.
    ``record_states`` also stores the true positions and velocities (for figures);
    ``initial_positions`` (N, d) fixes the start of every episode (the env's
    ``reset(options={"initial_positions": ...})``). ``progress``: an optional tqdm bar,
    advanced once per batched step. The rewards are always the honest ones (``reward="cost"``,
    :meth:`~formation_envs.config.EnvConfig.honest`), whatever training reward ``source`` has.
    """
    config = config_of(source).honest()  # a training reward option never enters the cost
    seeds = list(seeds)
    if not seeds:
        raise ValueError("rollout needs at least one seed")
    if max_batch is not None and (int(max_batch) != max_batch or max_batch < 1):
        raise ValueError(f"max_batch must be a positive integer, got {max_batch!r}")
    act = as_batch_policy(policy)
    size = len(seeds) if max_batch is None else int(max_batch)
    traces: list[Trace] = []
    for start in range(0, len(seeds), size):
        chunk = seeds[start : start + size]
        traces += _run(config, act, chunk, record_states, initial_positions, progress)
    return traces


def _run(
    config: EnvConfig,
    policy: BatchPolicy,
    seeds: list[int | None],
    record_states: bool,
    initial_positions: Array | None,
    progress: Any,
) -> list[Trace]:
    """The episodes of ``seeds`` in one engine of B = len(seeds) copies."""
    b, horizon = len(seeds), int(config.max_steps)
    engine = Engine(config, b)
    for c, s in enumerate(seeds):
        engine.seed(s, c)
    bind, reset = getattr(policy, "bind", None), getattr(policy, "reset", None)
    if bind is not None:
        bind(engine)
    obs = engine.reset(initial_positions=initial_positions)
    if reset is not None:
        reset(np.arange(b))
    failure = config.conditions.failure
    removes = failure is not None and failure.mode == "removed"
    shape = (b, config.n_agents, config.dim)

    info0 = engine.infos()
    info = {k: np.empty((horizon + 1, b)) for k in info0}
    for k, v in info0.items():
        info[k][0] = v
    rewards = np.empty((horizon, b))
    states = np.empty((2, horizon + 1, *shape)) if record_states else None
    if states is not None:
        states[:, 0] = engine.sim.q, engine.sim.qdot
    running = np.ones(b, dtype=bool)
    length = np.full(b, horizon)
    terminated = np.zeros(b, dtype=bool)
    for t in range(horizon):
        out = policy(obs)
        if isinstance(out, dict):
            raise ValueError(
                "the policy returned a dict of actions: wrap a PettingZoo-style policy "
                "(obs dict → action dict) in baselines.rollout.DictPolicy"
            )
        force = np.asarray(out, dtype=np.float32)
        if force.shape != shape:
            raise ValueError(f"the policy returned forces of shape {force.shape}, expected {shape}")
        live = running[:, None] & engine.alive if removes else running[:, None]
        if not live.all():  # finished copies and removed agents apply no force
            force = np.where(live[..., None], force, np.float32(0.0))
        res = engine.step(force)
        rewards[t] = res.rewards
        for k, v in res.infos.items():
            info[k][t + 1] = v
        if states is not None:
            states[:, t + 1] = engine.sim.q, engine.sim.qdot
        if progress is not None:
            progress.update(1)
        ended = running & (res.terminated | res.truncated)
        if ended.any():
            length[ended] = t + 1
            terminated[ended] = res.terminated[ended]
            running &= ~ended
            if not running.any():
                break
        obs = res.observations

    traces = []
    for c, seed in enumerate(seeds):
        n = int(length[c])
        tr = Trace(
            dt=float(config.dt),
            seed=seed,
            rewards=rewards[:n, c].copy(),
            info={k: v[: n + 1, c].copy() for k, v in info.items()},
            terminated=bool(terminated[c]),
            truncated=not terminated[c],
            config=config,
        )
        if states is not None:
            tr.positions, tr.velocities = states[0, : n + 1, c].copy(), states[1, : n + 1, c].copy()
        traces.append(tr)
    return traces

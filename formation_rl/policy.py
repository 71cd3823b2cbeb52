"""A trained run as a policy: the adapter that drives any env form with a saved model.

:func:`load_run_policy` turns a run directory (:mod:`formation_rl.runs`) into a
PettingZoo-style policy for ``baselines.evaluate``: ``actions = policy(obs_dict)`` and
``policy.batch(obs (B, N, size))``, returning *forces* through the run's action map
(:mod:`formation_rl.action_maps`); the normalisation statistics are applied with
``training=False``. A passive run's policy carries one energy tank per agent and copy
(:mod:`formation_rl.tank`): ``policy.reset(indices)`` refills the tanks of the copies that start
an episode (the batched evaluator's reset hook); a batch of another size than the tanks' starts
fresh tanks at T_0. :func:`live_policy` wraps the model being trained the same way (the
learning-curve evaluations of :mod:`formation_rl.evaluation`).

**What loading runs.** By default nothing from the directory is executed: ``run.json`` is
JSON, the weights and statistics are numbers (:mod:`formation_rl.artifacts`), and the model
and normaliser are rebuilt from the run's validated configuration. SB3's pickled
``model.zip``/``vecnormalize.pkl`` of older runs are read only with ``allow_pickle=True``
(which warns: a pickle can run any code).
"""

from __future__ import annotations

import contextlib
import random
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from formation_rl import artifacts, runs
from formation_rl.action_maps import BASELINE_MODES, ActionMap, compose_force, learner_obs
from formation_rl.algorithms import algo_class
from formation_rl.baseline import baseline_controller
from formation_rl.tank import EnergyTanks, make_tanks

Array = np.ndarray
#: The run.json entries a policy needs besides ``config``.
RUN_KEYS = ("env_args", "action_map", "n_agents", "obs_size")
#: The ``config`` entries that define the model (no default stands in for them).
CONFIG_KEYS = ("task", "conditions", "algo", "mode", "n_envs", "centralised", "augment", "hparams")


@dataclass
class RLPolicy:
    """A trained run as a policy: observations → forces (see the module docstring).

    Attributes:
        model: the SB3 model; vecnorm: its VecNormalize (``training=False``);
        action_map: unit action → force; centralised: one joint action for all agents;
        controller: the baseline (residual and passive modes, augmented observations);
        tanks: the agents' energy tanks (passive mode), ``levels`` (B, N) in J.
    """

    model: Any
    vecnorm: Any
    action_map: ActionMap
    centralised: bool
    controller: Any
    n_agents: int
    dim: int
    obs_size: int
    deterministic: bool = True
    tanks: EnergyTanks | None = None

    def reset(self, indices: Array | None = None) -> None:
        """Episode start of copies ``indices`` (default: all): refill their tanks to T_0."""
        if self.tanks is None:
            return
        if indices is not None:
            idx = np.asarray(indices, dtype=np.intp).reshape(-1)
            if idx.size and idx.max() >= self.tanks.num_envs:
                self.tanks.resize(int(idx.max()) + 1)
        self.tanks.reset(indices)

    def batch(self, obs: Array) -> Array:
        """Forces ``(..., N, d)`` from local observations ``(..., N, obs_size)`` (passive mode:
        ``(B, N, obs_size)`` or ``(N, obs_size)``, and the tanks are debited)."""
        obs = np.asarray(obs, dtype=float)
        if obs.shape[-2:] != (self.n_agents, self.obs_size):
            raise ValueError(
                f"observations must be shaped (..., {self.n_agents}, {self.obs_size}), "
                f"got {obs.shape}"
            )
        lead = obs.shape[:-2]
        tanks = self.tanks
        if tanks is not None:
            if len(lead) > 1:
                raise ValueError(f"a passive policy takes (B, N, size) observations, not {lead}")
            obs = obs.reshape(-1, self.n_agents, self.obs_size)
            if obs.shape[0] != tanks.num_envs:
                tanks.resize(obs.shape[0])
        amap = self.action_map
        base = self.controller.batch(obs) if amap.mode in BASELINE_MODES else None
        x = learner_obs(amap, obs, base, None if tanks is None else tanks.fraction)
        x = (
            x.reshape(-1, self.n_agents * x.shape[-1])
            if self.centralised
            else x.reshape(-1, x.shape[-1])
        )
        x = self.vecnorm.normalize_obs(x)
        a, _ = self.model.predict(x, deterministic=self.deterministic)
        a = np.clip(np.asarray(a, dtype=float), -1.0, 1.0).reshape(*obs.shape[:-1], self.dim)
        xi = obs[..., self.controller.layout.velocity_error]
        force = compose_force(amap, base, a, tanks, xi)
        return force.reshape(*lead, self.n_agents, self.dim)

    def __call__(self, observations: dict[str, Array]) -> dict[str, Array]:
        """Forces for the agents present in ``observations`` (an absent agent, e.g. a removed
        failed one, is given a zero observation, as the env reports for it)."""
        names = [f"agent_{i}" for i in range(self.n_agents)]
        unknown = [a for a in observations if a not in names]
        if unknown:
            raise ValueError(f"unknown agents {unknown}; this policy drives {names}")
        obs = np.zeros((self.n_agents, self.obs_size))
        for i, a in enumerate(names):
            if a in observations:
                obs[i] = observations[a]
        u = self.batch(obs)
        return {a: u[i].astype(np.float32) for i, a in enumerate(names) if a in observations}


def run_config(path: Path, run: dict[str, Any]):
    """The validated :class:`~formation_rl.config.TrainConfig` of ``run`` (its ``run.json``
    read from ``path``); ValueError naming the file and what is wrong."""
    from formation_rl.config import TrainConfig

    where = path / runs.RUN_JSON
    missing = [k for k in RUN_KEYS if k not in run]
    missing += [f"config.{k}" for k in CONFIG_KEYS if k not in run["config"]]
    if missing:
        raise ValueError(f"{where} is corrupt: missing {missing}")
    try:
        cfg = TrainConfig.from_dict(run["config"])
        ActionMap(**run["action_map"])
    except (TypeError, ValueError, KeyError) as exc:
        raise ValueError(f"{where} holds an invalid configuration: {exc}") from None
    if not isinstance(run["env_args"], dict) or run["env_args"] != cfg.env_args:
        raise ValueError(f"{where} is corrupt: env_args do not match its config")
    return cfg


@contextlib.contextmanager
def _kept_rng() -> Iterator[None]:
    """Leave the global random, numpy and torch generators as they were (building a model
    seeds them)."""
    import torch

    state = random.getstate(), np.random.get_state(), torch.get_rng_state()  # noqa: NPY002
    try:
        yield
    finally:
        random.setstate(state[0])
        np.random.set_state(state[1])  # noqa: NPY002
        torch.set_rng_state(state[2])


def rebuild(cfg, folder: Path):
    """(model, VecNormalize) of a run rebuilt from ``cfg`` as training builds them, with the
    weights and statistics of ``folder``'s ``model.pt``/``vecnormalize.json`` (numbers only;
    ValueError naming the file that is corrupt or does not fit)."""
    from formation_rl.trainer import make_model, make_train_env

    model_path, vn_path = folder / runs.MODEL_FILE, folder / runs.VECNORM_FILE
    state = artifacts.read_model(model_path)
    stats = artifacts.read_vecnormalize(vn_path)
    with _kept_rng():
        venv = make_train_env(cfg)
        artifacts.apply_vecnormalize(venv, stats, vn_path)
        model = make_model(cfg, venv)
    artifacts.apply_model(model, state, cfg.algo, model_path)
    return model, venv


def load_run_policy(
    path: str | Path,
    env=None,
    *,
    checkpoint: bool = False,
    deterministic: bool = True,
    allow_pickle: bool = False,
) -> RLPolicy:
    """Load a run directory as an :class:`RLPolicy` for ``env`` (any form of the run's task).

    ``env`` is checked against the run (task, agents, observation size, force bound); without
    it, the run's own task configuration is rebuilt. The final model is loaded if the run
    finished, else (or with ``checkpoint=True``) the newest complete checkpoint
    (:func:`formation_rl.runs.model_dir`). Nothing from the directory is executed (module
    docstring); ``allow_pickle=True`` instead unpickles SB3's ``model.zip`` and
    ``vecnormalize.pkl`` (older runs; only for files you trust). ValueError naming the file
    that is missing, corrupt or does not fit.
    """
    import torch

    torch.set_num_threads(1)
    path = Path(path)
    run = runs.read_run(path)
    cfg = run_config(path, run)
    if env is None:
        from formation_envs.env import FormationParallelEnv

        env = FormationParallelEnv(cfg.task, **run["env_args"])
    base = getattr(env, "unwrapped", env)
    config, layout = base.config, base.layout
    task = getattr(config.task, "name", None)
    if task is not None and task != cfg.task:
        raise ValueError(f"run {path} was trained on the {cfg.task} task, not {task}")
    amap = ActionMap(**run["action_map"])
    if layout.size != run["obs_size"] or config.n_agents != run["n_agents"]:
        raise ValueError(
            f"run {path} expects {run['n_agents']} agents with observations of size "
            f"{run['obs_size']}; the env has {config.n_agents} of size {layout.size}"
        )
    if not np.isclose(float(config.max_force), amap.bound):
        raise ValueError(
            f"run {path} was trained with the force bound ±{amap.bound} N; the env has "
            f"±{config.max_force} N (different conditions?)"
        )
    if allow_pickle:
        folder = runs.legacy_dir(path, checkpoint)
        model, vecnorm = artifacts.load_legacy(
            algo_class(cfg.algo), *(folder / n for n in runs.LEGACY_FILES[:2])
        )
    else:
        model, vecnorm = rebuild(cfg, runs.model_dir(path, checkpoint))
    vecnorm.training = False
    return RLPolicy(
        model=model,
        vecnorm=vecnorm,
        action_map=amap,
        centralised=cfg.centralised,
        controller=baseline_controller(
            config, layout, amap.bound, cfg.base_gains(), barrier=cfg.barrier
        ),
        n_agents=config.n_agents,
        dim=config.dim,
        obs_size=layout.size,
        deterministic=deterministic,
        tanks=make_tanks(config, amap),
    )


def live_policy(
    model,
    venv,
    action_map: ActionMap,
    controller,
    centralised: bool,
    tanks: EnergyTanks | None = None,
) -> RLPolicy:
    """The model being trained as an :class:`RLPolicy` on the train env's current statistics
    (``venv``: its VecNormalize); ``tanks``: fresh tanks for a passive run's evaluations."""
    return RLPolicy(
        model=model,
        vecnorm=venv,
        action_map=action_map,
        centralised=centralised,
        controller=controller,
        n_agents=len(controller.agents),
        dim=len(controller.target_velocity),
        obs_size=controller.layout.size,
        tanks=tanks,
    )

"""Saved training runs (``train.py``) and the policy adapter that drives an env with one.

A run directory holds (one source of truth for the layout: the constants below)::

    run.json             the training configuration, status, step count, wall-clock, steps/s
    model.zip            the final SB3 model (PPO or SAC)
    vecnormalize.pkl     its VecNormalize statistics (observation mean/var, reward scale)
    checkpoints/LATEST   name of the newest complete checkpoint, e.g. ``step_000123456``
    checkpoints/step_*/  model.zip, vecnormalize.pkl, state.json (+ replay_buffer.pkl for SAC)
    curve.csv            training episodes: timesteps, episode cost, length (per copy)
    eval_curve.csv       deterministic evaluation during training vs the baseline on fixed seeds
    tb/                  TensorBoard logs

:func:`load_run_policy` turns a run into a PettingZoo-style policy for
``baselines.evaluate``: ``actions = policy(obs_dict)`` and ``policy.batch(obs (B, N, size))``,
returning *forces*; the normalisation statistics are applied with ``training=False``.
"""

from __future__ import annotations

import json
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from baselines.residual import (
    ActionMap,
    augment_obs,
    compose_force,
    controller_for,
)

Array = np.ndarray

RUN_JSON = "run.json"
MODEL_FILE = "model.zip"
VECNORM_FILE = "vecnormalize.pkl"
REPLAY_FILE = "replay_buffer.pkl"
STATE_FILE = "state.json"
CHECKPOINTS = "checkpoints"
LATEST = "LATEST"
CURVE_FILE = "curve.csv"
EVAL_CURVE_FILE = "eval_curve.csv"
ALGOS = ("ppo", "sac")


def is_run_dir(path: str | Path) -> bool:
    """True if ``path`` is a directory written by ``train.py`` (has ``run.json``)."""
    p = Path(path)
    return p.is_dir() and (p / RUN_JSON).is_file()


def read_run(path: str | Path) -> dict[str, Any]:
    """The ``run.json`` of a run directory (ValueError if it is not one)."""
    p = Path(path)
    if not is_run_dir(p):
        raise ValueError(f"{p} is not a training run directory (no {RUN_JSON}); see train.py")
    return json.loads((p / RUN_JSON).read_text())


def latest_checkpoint(path: str | Path) -> Path | None:
    """The newest complete checkpoint directory of a run, or None."""
    marker = Path(path) / CHECKPOINTS / LATEST
    if not marker.is_file():
        return None
    ckpt = Path(path) / CHECKPOINTS / marker.read_text().strip()
    return ckpt if (ckpt / STATE_FILE).is_file() else None


def algo_class(name: str):
    """The SB3 algorithm class of ``"ppo"`` / ``"sac"``."""
    from stable_baselines3 import PPO, SAC

    table = {"ppo": PPO, "sac": SAC}
    if name not in table:
        raise ValueError(f"algo must be one of {ALGOS}, got {name!r}")
    return table[name]


def load_vecnormalize(path: str | Path):
    """The pickled VecNormalize of a run, detached from any env, with ``training=False``."""
    with open(path, "rb") as fh:
        vn = pickle.load(fh)
    vn.training = False
    return vn


def _model_files(path: Path, checkpoint: bool) -> tuple[Path, Path]:
    if not checkpoint and (path / MODEL_FILE).is_file():
        return path / MODEL_FILE, path / VECNORM_FILE
    ckpt = latest_checkpoint(path)
    if ckpt is None:
        raise ValueError(f"run {path} has neither a final {MODEL_FILE} nor a checkpoint")
    return ckpt / MODEL_FILE, ckpt / VECNORM_FILE


@dataclass
class RLPolicy:
    """A trained run as a policy: observations → forces (see the module docstring).

    Attributes:
        model: the SB3 model; vecnorm: its VecNormalize (``training=False``);
        action_map: unit action → force; centralised: one joint action for all agents;
        controller: the baseline (residual mode and augmented observations).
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

    def batch(self, obs: Array) -> Array:
        """Forces ``(..., N, d)`` from local observations ``(..., N, obs_size)``."""
        obs = np.asarray(obs, dtype=float)
        if obs.shape[-2:] != (self.n_agents, self.obs_size):
            raise ValueError(
                f"observations must be shaped (..., {self.n_agents}, {self.obs_size}), "
                f"got {obs.shape}"
            )
        lead = obs.shape[:-2]
        base = self.controller.batch(obs) if self.action_map.mode == "residual" else None
        x = augment_obs(obs, base) if self.action_map.augment else obs.astype(np.float32)
        x = (
            x.reshape(-1, self.n_agents * x.shape[-1])
            if self.centralised
            else x.reshape(-1, x.shape[-1])
        )
        x = self.vecnorm.normalize_obs(x)
        a, _ = self.model.predict(x, deterministic=self.deterministic)
        a = np.clip(np.asarray(a, dtype=float), -1.0, 1.0).reshape(*lead, self.n_agents, self.dim)
        return compose_force(self.action_map, base, a)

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


def load_run_policy(
    path: str | Path, env=None, *, checkpoint: bool = False, deterministic: bool = True
) -> RLPolicy:
    """Load a run directory as an :class:`RLPolicy` for ``env`` (any form of the run's task).

    ``env`` is checked against the run (task, agents, observation size, force bound); without
    it, the run's own task configuration is rebuilt. ``checkpoint=True`` loads the newest
    checkpoint even if the run finished (the final model otherwise, else the checkpoint).
    """
    import torch

    torch.set_num_threads(1)
    path = Path(path)
    run = read_run(path)
    cfg = run["config"]
    model_path, vn_path = _model_files(path, checkpoint)
    if env is None:
        from formation_envs.env import FormationParallelEnv

        env = FormationParallelEnv(cfg["task"], **run["env_args"])
    base = getattr(env, "unwrapped", env)
    config, layout = base.config, base.layout
    task = getattr(config.task, "name", None)
    if task is not None and task != cfg["task"]:
        raise ValueError(f"run {path} was trained on the {cfg['task']} task, not {task}")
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
    model = algo_class(cfg["algo"]).load(str(model_path), device="cpu")
    return RLPolicy(
        model=model,
        vecnorm=load_vecnormalize(vn_path),
        action_map=amap,
        centralised=bool(cfg["centralised"]),
        controller=controller_for(config, layout, amap.bound),
        n_agents=config.n_agents,
        dim=config.dim,
        obs_size=layout.size,
        deterministic=deterministic,
    )

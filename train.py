#!/usr/bin/env python
"""Train a residual or pure-RL formation controller with stable-baselines3 (PPO or SAC).

Usage::

    python train.py                        # the main job (below)
    python train.py --task bearing --conditions saturated --algo sac --mode pure \\
        --timesteps 300000 --seed 1 --out runs/my-run
    python train.py --resume runs/my-run   # continue a killed run from its last checkpoint
    python -m baselines.evaluate --task bearing --conditions saturated --policy runs/my-run

**Main job** (no arguments): residual PPO on the distance task (random starts) under the
"hard" benchmark condition, :data:`MAIN_TIMESTEPS` agent-steps (about 10 minutes on the 2-core
reference machine, measured single-threaded), then the saved policy and the baseline are
evaluated on the same :data:`EVAL_EPISODES` seeded episodes; the comparison table is printed
and written, with learning curves, into ``--out`` (default
``runs/<task>-<conditions>-<algo>-<mode>-seed<k>``).

**Routes.** Parameter sharing (default): one policy acting on each agent's local observation,
trained on :class:`~formation_envs.vector.SharedPolicyVecEnv` (``n_envs`` formation copies ×
N agents sub-environments; every SB3 *timestep* is one agent's transition), with the action map
of :mod:`baselines.residual` as a ``VecEnvWrapper``. ``--centralised``: one policy on the joint
observation/action of the ``gymnasium.make`` view (``n_envs`` envs in a ``DummyVecEnv``; a
timestep is one joint transition). Both: ``VecMonitor`` (episode statistics from the raw reward)
inside ``VecNormalize`` (observation and reward normalisation, saved with the model; evaluation
uses the saved statistics with ``training=False``).

**Seeding.** ``--seed k`` seeds torch/numpy/SB3 with k and formation copy c with
``ENV_SEED_STRIDE · k + c``; two runs with the same arguments give identical parameters
(single-threaded CPU). Evaluation episodes use ``reset(seed=EVAL_SEED + j)``, disjoint from
training seeds.

**Run directory** (layout in :mod:`baselines.rl`): ``run.json``, ``model.zip`` +
``vecnormalize.pkl``, ``checkpoints/`` (every ``--checkpoint-every`` steps, at a rollout
boundary: model, statistics, step count, SAC replay buffer), ``curve.csv`` (training episodes),
``eval_curve.csv`` (deterministic policy vs the baseline on :data:`CURVE_EPISODES` fixed seeds at
every checkpoint), ``tb/`` (TensorBoard), ``evaluation.md``/``.csv``, ``learning_curve.png``.
Progress: a tqdm bar on stderr (a callback; SB3's own ``progress_bar=True`` would need
``rich``); ``tensorboard --logdir runs/<name>/tb`` shows SB3's training scalars and the
``eval/`` curve points. ``--resume DIR`` reloads the newest checkpoint and continues the step
count; only the steps since that checkpoint are lost (a resumed run is reproducible from its
checkpoint, not bit-identical to an uninterrupted one: the episodes in progress restart).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from baselines.rl import (
    ALGOS,
    CHECKPOINTS,
    CURVE_FILE,
    EVAL_CURVE_FILE,
    LATEST,
    MODEL_FILE,
    REPLAY_FILE,
    RUN_JSON,
    STATE_FILE,
    VECNORM_FILE,
    RLPolicy,
    algo_class,
    latest_checkpoint,
    read_run,
)

#: Default budget of the main job (agent-steps): ≈ 10 min single-threaded on an otherwise idle
#: core of the 2-core machine (training steps/s: docs/rl_benchmark.md, "Training cost").
MAIN_TIMESTEPS = 5_000_000
MAIN_TASK = "distance"
MAIN_CONDITIONS = "hard"
#: Evaluation episodes (seeds EVAL_SEED …) of the final comparison, and of each curve point.
EVAL_EPISODES = 20
CURVE_EPISODES = 10
EVAL_SEED = 1_000_000
#: Formation copy c of a run with --seed k is seeded ENV_SEED_STRIDE · k + c.
ENV_SEED_STRIDE = 1000
#: Checkpoints kept on disk (the newest ones).
KEEP_CHECKPOINTS = 2

PPO_DEFAULTS: dict[str, Any] = {
    # None → one episode (max_steps) per sub-env and rollout: copies start together, so a
    # shorter rollout would show each update only one phase of the episodes
    "n_steps": None,
    "batch_size": None,  # None → a tenth of a rollout (n_steps · n_envs · N)
    "n_epochs": 5,
    "learning_rate": 3e-4,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "max_grad_norm": 0.5,
}
SAC_DEFAULTS: dict[str, Any] = {
    "learning_rate": 3e-4,
    "buffer_size": 300_000,
    "learning_starts": 5_000,
    "batch_size": 256,
    "tau": 0.005,
    "gamma": 0.99,
    "train_freq": 1,  # one vec-step (n_envs · N transitions) between updates
    "gradient_steps": 2,
}
NET_ARCH = [64, 64]
LOG_STD_INIT = {"ppo": -1.0, "sac": -3.0}


# =============================================================================== config
@dataclass
class TrainConfig:
    """Everything that defines a run (saved as ``run.json["config"]``)."""

    task: str = MAIN_TASK
    conditions: str | None = MAIN_CONDITIONS
    algo: str = "ppo"
    mode: str = "residual"
    timesteps: int = MAIN_TIMESTEPS
    seed: int = 0
    n_envs: int = 8
    centralised: bool = False
    augment: bool = False
    residual_scale: float | None = None
    preset: str | None = None
    checkpoint_every: int | None = None
    eval_episodes: int = EVAL_EPISODES
    curve_episodes: int = CURVE_EPISODES
    hparams: dict[str, Any] = field(default_factory=dict)
    env_kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from baselines.residual import MODES
        from formation_envs.conditions import BENCHMARK_CONDITIONS
        from formation_envs.tasks import TASKS

        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; choose from {sorted(TASKS)}")
        if self.conditions is not None and self.conditions not in BENCHMARK_CONDITIONS:
            raise ValueError(
                f"unknown conditions {self.conditions!r}; choose from "
                f"{sorted(BENCHMARK_CONDITIONS)} or 'none'"
            )
        if self.algo not in ALGOS:
            raise ValueError(f"--algo must be one of {ALGOS}, got {self.algo!r}")
        if self.mode not in MODES:
            raise ValueError(f"--mode must be one of {MODES}, got {self.mode!r}")
        for name in ("timesteps", "n_envs", "eval_episodes", "curve_episodes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(
                    f"--{name.replace('_', '-')} must be a positive integer, got {v!r}"
                )
        if self.n_envs > ENV_SEED_STRIDE:
            raise ValueError(
                f"--n-envs must be ≤ {ENV_SEED_STRIDE} (seed layout), got {self.n_envs}"
            )
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"--seed must be a non-negative integer, got {self.seed!r}")
        if self.checkpoint_every is not None and self.checkpoint_every < 1:
            raise ValueError(f"--checkpoint-every must be ≥ 1, got {self.checkpoint_every}")
        if self.augment and self.mode != "residual":
            raise ValueError("--augment appends the baseline force: it needs --mode residual")
        defaults = PPO_DEFAULTS if self.algo == "ppo" else SAC_DEFAULTS
        unknown = set(self.hparams) - set(defaults) - {"log_std_init", "net_arch"}
        if unknown:
            raise ValueError(
                f"unknown --hp keys {sorted(unknown)} for {self.algo}; allowed: "
                f"{sorted(defaults) + ['log_std_init', 'net_arch']}"
            )

    @property
    def env_args(self) -> dict[str, Any]:
        """Keyword arguments of every env of this run."""
        kw = dict(self.env_kwargs)
        if self.conditions is not None:
            kw["conditions"] = self.conditions
        if self.preset is not None:
            kw["preset"] = self.preset
        return kw

    @property
    def name(self) -> str:
        cent = "-centralised" if self.centralised else ""
        return (
            f"{self.task}-{self.conditions or 'default'}-{self.algo}-{self.mode}{cent}"
            f"-seed{self.seed}"
        )

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def _hp_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python train.py",
        description="Train residual/pure RL formation controllers (SB3 PPO/SAC); with no "
        "arguments, the main job (residual PPO, distance task, 'hard' conditions, ~10 min).",
    )
    p.add_argument("--task", default=MAIN_TASK, help="task name (default: %(default)s)")
    p.add_argument(
        "--conditions",
        default=MAIN_CONDITIONS,
        help="benchmark condition bundle (nominal, saturated, mismatch, noisy, "
        "hard, …) or 'none' (default: %(default)s)",
    )
    p.add_argument("--algo", choices=ALGOS, default="ppo")
    p.add_argument(
        "--mode",
        choices=("residual", "pure"),
        default="residual",
        help="residual: baseline + σ_res·a; pure: σ_pure·a (baselines.residual)",
    )
    p.add_argument(
        "--timesteps",
        type=int,
        default=None,
        help=f"total agent-steps (default {MAIN_TIMESTEPS}: ≈ 10 min)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-envs", type=int, default=8, help="formation copies stepped together")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="run directory (default runs/<task>-<conditions>-<algo>-<mode>-seed<k>)",
    )
    p.add_argument(
        "--resume",
        type=Path,
        default=None,
        help="continue the run in this directory from its newest checkpoint "
        "(--timesteps then sets a new total)",
    )
    p.add_argument(
        "--centralised",
        action="store_true",
        help="one policy on the joint observation (gymnasium view) instead of parameter sharing",
    )
    p.add_argument(
        "--augment",
        action="store_true",
        help="append the baseline force u^base_i to the learner's observation",
    )
    p.add_argument(
        "--residual-scale",
        type=float,
        default=None,
        help="σ (N) of the action map (default: baselines.residual.default_scales)",
    )
    p.add_argument("--preset", default=None, help="env preset (default: random starts)")
    p.add_argument(
        "--checkpoint-every",
        type=int,
        default=None,
        help="agent-steps between checkpoints (default: timesteps / 10)",
    )
    p.add_argument(
        "--eval-episodes",
        type=int,
        default=EVAL_EPISODES,
        help="seeded episodes of the final comparison (default: %(default)s)",
    )
    p.add_argument(
        "--curve-episodes",
        type=int,
        default=CURVE_EPISODES,
        help="seeded episodes per learning-curve point (default: %(default)s)",
    )
    p.add_argument(
        "--hp",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override an algorithm hyperparameter (JSON value), e.g. --hp gamma=0.995",
    )
    p.add_argument("--max-steps", type=int, default=None, help="episode length (env default)")
    p.add_argument("--no-eval", action="store_true", help="skip the final comparison")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument(
        "--stop-after",
        type=int,
        default=None,
        help="stop as if killed once this many agent-steps are done (no final "
        "save; for testing --resume)",
    )
    return p.parse_args(argv)


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    hp = {}
    for item in args.hp:
        if "=" not in item:
            raise ValueError(f"--hp expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        hp[k.strip()] = _hp_value(v)
    env_kwargs = {} if args.max_steps is None else {"max_steps": args.max_steps}
    return TrainConfig(
        task=args.task,
        conditions=None if args.conditions in (None, "none") else args.conditions,
        algo=args.algo,
        mode=args.mode,
        timesteps=MAIN_TIMESTEPS if args.timesteps is None else args.timesteps,
        seed=args.seed,
        n_envs=args.n_envs,
        centralised=args.centralised,
        augment=args.augment,
        residual_scale=args.residual_scale,
        preset=args.preset,
        checkpoint_every=args.checkpoint_every,
        eval_episodes=args.eval_episodes,
        curve_episodes=args.curve_episodes,
        hparams=hp,
        env_kwargs=env_kwargs,
    )


# =============================================================================== envs, model
def gym_id(task: str) -> str:
    from formation_envs import GYM_IDS

    return next(k for k, v in GYM_IDS.items() if v == task)


def make_base_env(cfg: TrainConfig):
    """The learner-facing VecEnv before normalisation: action map + VecMonitor."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    from baselines.residual import ResidualGymWrapper, ResidualVecEnv
    from formation_envs.vector import SharedPolicyVecEnv

    kw = cfg.env_args
    if cfg.centralised:
        import gymnasium as gym

        def make_one():
            return ResidualGymWrapper(
                gym.make(gym_id(cfg.task), **kw), cfg.mode, cfg.residual_scale, cfg.augment
            )

        venv = DummyVecEnv([make_one for _ in range(cfg.n_envs)])
    else:
        venv = ResidualVecEnv(
            SharedPolicyVecEnv(cfg.task, cfg.n_envs, **kw),
            cfg.mode,
            cfg.residual_scale,
            cfg.augment,
        )
    return VecMonitor(venv)


def action_map_of(venv):
    """The :class:`~baselines.residual.ActionMap` inside a train env (either route)."""
    from baselines.residual import ResidualVecEnv

    v = venv
    while hasattr(v, "venv"):
        if isinstance(v, ResidualVecEnv):
            return v.action_map, v.controller
        v = v.venv
    wrapper = v.envs[0]  # DummyVecEnv of ResidualGymWrapper
    return wrapper.action_map, wrapper.controller


def make_train_env(cfg: TrainConfig):
    """VecNormalize(VecMonitor(action map(env))) seeded for ``cfg.seed`` (module docstring)."""
    from stable_baselines3.common.vec_env import VecNormalize

    gamma = {**(PPO_DEFAULTS if cfg.algo == "ppo" else SAC_DEFAULTS), **cfg.hparams}["gamma"]
    return VecNormalize(make_base_env(cfg), norm_obs=True, norm_reward=True, gamma=gamma)


def seed_envs(venv, cfg: TrainConfig, seed: int) -> None:
    """Copy c of the next reset gets ``ENV_SEED_STRIDE · seed + c``."""
    venv.seed(ENV_SEED_STRIDE * seed)


def hyperparameters(cfg: TrainConfig) -> tuple[dict[str, Any], dict[str, Any]]:
    """The effective (algorithm kwargs, policy kwargs) of a run: defaults updated by --hp."""
    hp = {**(PPO_DEFAULTS if cfg.algo == "ppo" else SAC_DEFAULTS), **cfg.hparams}
    if cfg.algo == "ppo" and (hp["n_steps"] is None or hp["batch_size"] is None):
        from formation_envs.config import make_config

        config = make_config(cfg.task, **cfg.env_args)
        if hp["n_steps"] is None:
            hp["n_steps"] = int(config.max_steps)
        if hp["batch_size"] is None:
            per_step = cfg.n_envs * (1 if cfg.centralised else config.n_agents)
            hp["batch_size"] = max(64, hp["n_steps"] * per_step // 10)
    policy_kwargs = {
        "net_arch": hp.pop("net_arch", NET_ARCH),
        "log_std_init": hp.pop("log_std_init", LOG_STD_INIT[cfg.algo]),
    }
    if cfg.algo == "sac":
        hp["buffer_size"] = min(int(hp["buffer_size"]), cfg.timesteps)
    return hp, policy_kwargs


def make_model(cfg: TrainConfig, venv, out: Path):
    """A fresh SB3 model for the run (:func:`hyperparameters`)."""
    import torch

    hp, policy_kwargs = hyperparameters(cfg)
    torch.manual_seed(cfg.seed)
    model = algo_class(cfg.algo)(
        "MlpPolicy",
        venv,
        seed=cfg.seed,
        device="cpu",
        verbose=0,
        tensorboard_log=str(out / "tb"),
        policy_kwargs=policy_kwargs,
        **hp,
    )
    seed_envs(venv, cfg, cfg.seed)
    return model


def live_policy(model, venv, cfg: TrainConfig) -> RLPolicy:
    """The model being trained as an :class:`~baselines.rl.RLPolicy` (current statistics)."""
    amap, ctrl = action_map_of(venv)
    return RLPolicy(
        model=model,
        vecnorm=venv,
        action_map=amap,
        centralised=cfg.centralised,
        controller=ctrl,
        n_agents=len(ctrl.agents),
        dim=len(ctrl.target_velocity),
        obs_size=ctrl.layout.size,
    )


# =============================================================================== evaluation
def batched_costs(policy, cfg: TrainConfig, episodes: int, seed: int = EVAL_SEED) -> np.ndarray:
    """Episode costs −Σr of ``episodes`` seeded episodes (copy j ↔ ``reset(seed=seed + j)``),
    all stepped in one batched env; ``policy.batch(obs (B, N, size)) → forces``."""
    from formation_envs.vector import SharedPolicyVecEnv

    venv = SharedPolicyVecEnv(cfg.task, episodes, seed=seed, **cfg.env_args)
    n = venv.n_agents
    obs = venv.reset()
    cost = np.zeros(episodes)
    running = np.ones(episodes, dtype=bool)
    while running.any():
        force = np.asarray(policy.batch(venv.copy_view(obs)), dtype=np.float32)
        obs, rewards, dones, _ = venv.step(force.reshape(venv.num_envs, -1))
        cost -= np.where(running, rewards[::n], 0.0)
        running &= ~dones[::n]
    return cost


def env_fingerprint(cfg: TrainConfig) -> list[float]:
    """The baseline's mean and std episode cost on the CURVE_EPISODES curve seeds: stored in
    ``run.json`` so a run trained on a different version of the env (or of its conditions) is
    recognised (``scripts/rl_benchmark.py`` retrains it, ``--resume`` warns)."""
    from baselines.residual import controller_for
    from formation_envs.config import make_config

    config = make_config(cfg.task, **cfg.env_args)
    ctrl = controller_for(config, _layout(config), config.max_force)
    c = batched_costs(ctrl, cfg, cfg.curve_episodes)
    return [float(c.mean()), float(c.std())]


def _layout(config):
    from formation_envs.observation import ObservationBuilder

    return ObservationBuilder(config.formation).layout


def compare(
    run_dir: Path,
    cfg: TrainConfig,
    episodes: int,
    policies: dict[str, str] | None = None,
    progress: bool = False,
) -> tuple[list[dict], list[dict]]:
    """Metrics of the baseline and the saved run on the same seeded episodes (EVAL_SEED + j),
    via ``baselines.evaluate``: (Markdown cells rows, CSV summary rows)."""
    from baselines.evaluate import evaluate
    from baselines.metrics import summarise, summary_cells

    policies = policies or {"baseline": "baseline", f"{cfg.algo} {cfg.mode}": str(run_dir)}
    rows, csv_rows = [], []
    for label, spec in policies.items():
        ms = evaluate(
            cfg.task,
            cfg.preset,
            episodes=episodes,
            seed=EVAL_SEED,
            policy=spec,
            conditions=cfg.conditions,
            env_kwargs=dict(cfg.env_kwargs),
        )
        s = summarise(ms)
        rows.append({"policy": label, **summary_cells(s)})
        csv_rows.append({"policy": label, **s})
    return rows, csv_rows


def read_csv(path: Path) -> list[dict[str, float]]:
    if not path.is_file():
        return []
    with path.open() as fh:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def plot_curves(run_dir: Path, title: str | None = None) -> Path:
    """``learning_curve.png``: training-episode cost (rolling mean) and the deterministic
    evaluation cost vs agent-steps, with the baseline's cost on the same seeds as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train_rows = read_csv(run_dir / CURVE_FILE)
    eval_rows = read_csv(run_dir / EVAL_CURVE_FILE)
    fig, ax = plt.subplots(figsize=(7, 4))
    if train_rows:
        t = np.array([r["timesteps"] for r in train_rows])
        c = np.array([r["cost"] for r in train_rows])
        w = max(1, len(c) // 30)
        smooth = np.convolve(c, np.ones(w) / w, mode="valid")
        ax.plot(t[w - 1 :], smooth, color="0.6", lw=1, label=f"training episodes (mean of {w})")
    if eval_rows:
        t = np.array([r["timesteps"] for r in eval_rows])
        m = np.array([r["cost_mean"] for r in eval_rows])
        s = np.array([r["cost_std"] for r in eval_rows])
        ax.plot(t, m, "o-", color="C0", label="deterministic policy (eval seeds)")
        ax.fill_between(t, m - s, m + s, color="C0", alpha=0.15)
        ax.axhline(
            eval_rows[0]["baseline_cost_mean"],
            color="C3",
            ls="--",
            label="baseline (same eval seeds)",
        )
    ax.set_xlabel("agent-steps")
    ax.set_ylabel("episode cost −Σr")
    ax.set_yscale("log")
    ax.set_title(title or run_dir.name)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = run_dir / "learning_curve.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# =============================================================================== callbacks
class RunCallback(BaseCallback):
    """Progress bar (tqdm), episode log, checkpoints and learning-curve evaluations."""

    def __init__(self, trainer: Trainer) -> None:
        super().__init__()
        self.tr = trainer
        self.bar: Any = None
        self.last = 0

    def _on_training_start(self) -> None:
        from tqdm import tqdm

        self.last = self.num_timesteps
        self.bar = tqdm(
            total=self.tr.target,
            initial=self.num_timesteps,
            unit="step",
            disable=not self.tr.progress,
            file=sys.stderr,
            desc=self.tr.cfg.name,
            smoothing=0.1,
        )

    def _on_rollout_start(self) -> None:  # a rollout boundary: parameters are current
        if self.num_timesteps - self.tr.last_checkpoint >= self.tr.checkpoint_every:
            self.tr.checkpoint(self.model)

    def _on_step(self) -> bool:
        infos, dones = self.locals["infos"], self.locals["dones"]
        stride = self.tr.stride
        for k in np.flatnonzero(dones).tolist():
            ep = infos[k].get("episode")
            if ep is not None and k % stride == 0:  # one row per copy, not per agent
                self.tr.episodes.append((self.num_timesteps, -float(ep["r"]), int(ep["l"])))
        if self.bar is not None:
            self.bar.update(self.num_timesteps - self.last)
        self.last = self.num_timesteps
        stop = self.tr.stop_after
        return stop is None or self.num_timesteps < stop

    def _on_training_end(self) -> None:
        if self.bar is not None:
            self.bar.close()


# =============================================================================== trainer
class Trainer:
    """One run: build or resume, learn with checkpoints, save (see the module docstring)."""

    def __init__(
        self, cfg: TrainConfig, out: Path, *, progress: bool = True, stop_after: int | None = None
    ) -> None:
        self.cfg, self.out = cfg, Path(out)
        self.progress, self.stop_after = progress, stop_after
        self.target = cfg.timesteps
        self.checkpoint_every = cfg.checkpoint_every or max(1, cfg.timesteps // 10)
        self.last_checkpoint = 0
        self.episodes: list[tuple[int, float, int]] = []
        self.train_seconds = 0.0  # accumulated over sessions: learning only
        self.eval_seconds = 0.0  # checkpoints and learning-curve evaluations
        self.baseline_curve: tuple[float, ...] | None = None  # env_fingerprint
        self._t0 = 0.0
        self.venv = self.model = None

    @property
    def stride(self) -> int:
        return 1 if self.cfg.centralised else self.venv.unwrapped.n_agents

    # ------------------------------------------------------------------ run.json
    def write_run(self, status: str, num_timesteps: int) -> None:
        amap, ctrl = action_map_of(self.venv)
        run = {
            "config": asdict(self.cfg),
            "env_args": self.cfg.env_args,
            "baseline_curve": list(self.baseline_curve or ()),
            "hyperparameters": dict(
                zip(("algorithm", "policy"), hyperparameters(self.cfg), strict=True)
            ),
            "status": status,
            "num_timesteps": int(num_timesteps),
            "train_seconds": self.train_seconds,
            "checkpoint_seconds": self.eval_seconds,
            "steps_per_second": num_timesteps / max(self.train_seconds, 1e-9),
            "action_map": amap.to_dict(),
            "n_agents": len(ctrl.agents),
            "obs_size": ctrl.layout.size,
            "env_seed_stride": ENV_SEED_STRIDE,
            "eval_seed": EVAL_SEED,
            "torch_threads": _torch_threads(),
            "load_average": list(os.getloadavg()),
            "versions": _versions(),
        }
        _atomic_write(self.out / RUN_JSON, json.dumps(run, indent=2))

    # ------------------------------------------------------------------ checkpoints
    def _elapsed(self) -> float:
        now = time.perf_counter()
        dt, self._t0 = now - self._t0, now
        return dt

    def checkpoint(self, model) -> None:
        """Save model, statistics, step count (+ SAC buffer); append a learning-curve point."""
        self.train_seconds += self._elapsed()
        steps = int(model.num_timesteps)
        t = time.perf_counter()
        if self.cfg.curve_episodes:
            self.curve_point(model, steps)
        root = self.out / CHECKPOINTS
        ckpt = root / f"step_{steps:012d}"
        tmp = root / f".tmp_{steps:012d}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        model.save(tmp / MODEL_FILE)
        self.venv.save(tmp / VECNORM_FILE)
        if hasattr(model, "replay_buffer"):
            model.save_replay_buffer(tmp / REPLAY_FILE)
        self.flush_episodes()
        state = {
            "num_timesteps": steps,
            "train_seconds": self.train_seconds,
            "checkpoint_seconds": self.eval_seconds,
            "baseline_curve": list(self.baseline_curve),
            "config": asdict(self.cfg),
        }
        (tmp / STATE_FILE).write_text(json.dumps(state, indent=2))
        shutil.rmtree(ckpt, ignore_errors=True)
        os.replace(tmp, ckpt)
        _atomic_write(root / LATEST, ckpt.name)
        for old in sorted(root.glob("step_*"))[:-KEEP_CHECKPOINTS]:
            shutil.rmtree(old, ignore_errors=True)
        self.last_checkpoint = steps
        self.eval_seconds += time.perf_counter() - t
        self.write_run("running", steps)
        self._t0 = time.perf_counter()

    def curve_point(self, model, steps: int) -> None:
        """Deterministic cost of the current policy on CURVE_EPISODES fixed seeds."""
        c = batched_costs(
            live_policy(model, self.venv, self.cfg), self.cfg, self.cfg.curve_episodes
        )
        model.logger.record("eval/cost_mean", float(c.mean()))
        model.logger.record("eval/baseline_cost_mean", self.baseline_curve[0])
        _append_csv(
            self.out / EVAL_CURVE_FILE,
            ["timesteps", "cost_mean", "cost_std", "baseline_cost_mean", "baseline_cost_std"],
            [(steps, float(c.mean()), float(c.std()), *self.baseline_curve)],
        )

    def flush_episodes(self) -> None:
        _append_csv(self.out / CURVE_FILE, ["timesteps", "cost", "length"], self.episodes)
        self.episodes = []

    # ------------------------------------------------------------------ build / resume
    def start(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        for name in (CURVE_FILE, EVAL_CURVE_FILE):
            (self.out / name).unlink(missing_ok=True)
        shutil.rmtree(self.out / CHECKPOINTS, ignore_errors=True)
        shutil.rmtree(self.out / "tb", ignore_errors=True)
        self.venv = make_train_env(self.cfg)
        self.model = make_model(self.cfg, self.venv, self.out)
        self.baseline_curve = tuple(env_fingerprint(self.cfg))
        self.write_run("running", 0)
        self.reset_num_timesteps = True

    def resume(self) -> None:
        from stable_baselines3.common.vec_env import VecNormalize

        ckpt = latest_checkpoint(self.out)
        if ckpt is None:
            raise ValueError(f"{self.out} has no complete checkpoint to resume from")
        state = json.loads((ckpt / STATE_FILE).read_text())
        steps = int(state["num_timesteps"])
        self.train_seconds = state["train_seconds"]
        self.eval_seconds = state["checkpoint_seconds"]
        self.baseline_curve = tuple(state["baseline_curve"])
        now = env_fingerprint(self.cfg)
        if not np.allclose(now, self.baseline_curve, rtol=1e-9):
            print(
                f"warning: the env changed since this run started (baseline cost on the curve "
                f"seeds {self.baseline_curve[0]:.6g} then, {now[0]:.6g} now)",
                file=sys.stderr,
            )
        self.last_checkpoint = steps
        for name, col in ((CURVE_FILE, "timesteps"), (EVAL_CURVE_FILE, "timesteps")):
            _truncate_csv(self.out / name, col, steps)
        self.venv = VecNormalize.load(str(ckpt / VECNORM_FILE), make_base_env(self.cfg))
        self.venv.training = True
        self.model = algo_class(self.cfg.algo).load(
            str(ckpt / MODEL_FILE), env=self.venv, device="cpu"
        )
        if (ckpt / REPLAY_FILE).is_file():
            self.model.load_replay_buffer(ckpt / REPLAY_FILE)
        fresh = self.cfg.seed + steps  # new episodes after the restart: a fresh, fixed seed
        self.model.set_random_seed(fresh)
        seed_envs(self.venv, self.cfg, fresh)
        self.reset_num_timesteps = False
        print(f"resuming {self.out} from {ckpt.name} ({steps} steps)", file=sys.stderr)

    # ------------------------------------------------------------------ learn
    def learn(self) -> bool:
        """Train up to the target; True if finished (False: stopped by --stop-after)."""
        model = self.model
        remaining = self.target - model.num_timesteps
        if remaining > 0:
            self._t0 = time.perf_counter()
            try:
                model.learn(
                    remaining,
                    callback=RunCallback(self),
                    tb_log_name="run",
                    reset_num_timesteps=self.reset_num_timesteps,
                )
            except KeyboardInterrupt:
                print(
                    f"\ninterrupted; continue from the last checkpoint with "
                    f"python train.py --resume {self.out}",
                    file=sys.stderr,
                )
                raise SystemExit(130) from None
            self.train_seconds += self._elapsed()
        if self.stop_after is not None and model.num_timesteps < self.target:
            return False
        if self.cfg.curve_episodes and model.num_timesteps > self.last_checkpoint:
            t = time.perf_counter()
            self.curve_point(model, int(model.num_timesteps))  # the final policy's point
            self.eval_seconds += time.perf_counter() - t
        model.save(self.out / MODEL_FILE)
        self.venv.save(self.out / VECNORM_FILE)
        self.flush_episodes()
        self.write_run("done", model.num_timesteps)
        return True


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _append_csv(path: Path, header: list[str], rows: list[tuple]) -> None:
    new = not path.is_file()
    with path.open("a", newline="") as fh:
        w = csv.writer(fh)
        if new:
            w.writerow(header)
        w.writerows(rows)


def _truncate_csv(path: Path, column: str, limit: int) -> None:
    """Drop rows logged after the checkpoint (they are re-done after a resume)."""
    if not path.is_file():
        return
    with path.open() as fh:
        rows = list(csv.reader(fh))
    if not rows:
        return
    col = rows[0].index(column)
    kept = [rows[0]] + [r for r in rows[1:] if float(r[col]) <= limit]
    with path.open("w", newline="") as fh:
        csv.writer(fh).writerows(kept)


def _torch_threads() -> int:
    import torch

    return int(torch.get_num_threads())


def _versions() -> dict[str, str]:
    import gymnasium
    import stable_baselines3
    import torch

    return {
        "stable_baselines3": stable_baselines3.__version__,
        "torch": torch.__version__,
        "gymnasium": gymnasium.__version__,
    }


# =============================================================================== main
def default_out(cfg: TrainConfig) -> Path:
    return Path("runs") / cfg.name


def run(
    cfg: TrainConfig,
    out: Path,
    *,
    resume: bool = False,
    progress: bool = True,
    evaluate: bool = True,
    stop_after: int | None = None,
) -> dict[str, Any]:
    """Train (or resume) one run, then optionally compare it with the baseline; returns
    ``run.json`` (with ``"comparison"`` rows when evaluated)."""
    import torch

    torch.set_num_threads(1)
    tr = Trainer(cfg, out, progress=progress, stop_after=stop_after)
    if resume:
        tr.resume()
    else:
        tr.start()
    done = tr.learn()
    info = read_run(out)
    if not done:
        print(
            f"stopped at {info['num_timesteps']} steps; continue with "
            f"python train.py --resume {out}",
            file=sys.stderr,
        )
        return info
    plot_curves(out)
    if evaluate:
        from baselines.metrics import markdown_table, write_csv

        rows, csv_rows = compare(out, cfg, cfg.eval_episodes)
        table = markdown_table(rows)
        head = (
            f"{cfg.name}: {info['num_timesteps']} agent-steps in "
            f"{info['train_seconds']:.0f} s ({info['steps_per_second']:.0f} steps/s); "
            f"{cfg.eval_episodes} episodes, seeds {EVAL_SEED}…\n\n"
        )
        print(head + table, end="")
        (out / "evaluation.md").write_text(head + table)
        write_csv(out / "evaluation.csv", csv_rows)
        info["comparison"] = csv_rows
    return info


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """CLI entry point; returns the run's ``run.json`` (plus the comparison when evaluated)."""
    args = parse_args(argv)
    try:
        if args.resume is not None:
            saved = read_run(args.resume)
            cfg = TrainConfig.from_dict(saved["config"])
            if args.timesteps is not None:
                cfg.timesteps = args.timesteps
            out = args.resume
        else:
            cfg = config_from_args(args)
            out = args.out or default_out(cfg)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from exc
    return run(
        cfg,
        out,
        resume=args.resume is not None,
        progress=not args.no_progress,
        evaluate=not args.no_eval,
        stop_after=args.stop_after,
    )


if __name__ == "__main__":
    main()

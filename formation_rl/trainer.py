"""One training run: build or resume the env and model, learn with checkpoints, save.

**Routes.** Parameter sharing (default): one policy acting on each agent's local observation,
trained on :class:`~formation_envs.vector.SharedPolicyVecEnv` (``n_envs`` formation copies ×
N agents sub-environments; every SB3 *timestep* is one agent's transition), with the action map
as :class:`~formation_rl.wrappers.ResidualVecEnv`. Centralised: one policy on the joint
observation/action of the ``gymnasium.make`` view (``n_envs`` envs in a ``DummyVecEnv``; a
timestep is one joint transition). Episode statistics of the raw reward: the shared env's own
``"episode"`` info, once per formation episode with the formation's return (so also with
per-agent rewards, ``--local-reward``); the centralised route's ``VecMonitor``. Both inside
``VecNormalize`` (observation and reward normalisation, saved with the model; evaluation uses
the saved statistics with ``training=False``).

**Seeding.** Seed k seeds torch/numpy/SB3 with k and formation copy c with
``ENV_SEED_STRIDE · k + c`` (:func:`~formation_rl.config.env_seed`; k in [0, 2**32)); two runs
with the same arguments give identical parameters (single-threaded CPU). A resumed run reseeds
with (k + checkpoint steps) mod 2**32 (:func:`~formation_rl.config.resume_seed`): it is reproducible
from its checkpoint, not bit-identical to an uninterrupted one (the episodes in progress
restart).

**Checkpoints** (layout: :mod:`formation_rl.runs`) every ``checkpoint_every`` agent-steps, at a
rollout boundary, each with a learning-curve point (:mod:`formation_rl.evaluation`).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from formation_rl import artifacts, curves, runs
from formation_rl.algorithms import algo_class, get_algorithm, model_kwargs, zero_action_output
from formation_rl.config import (
    BARRIER_ENV,
    ENV_SEED_STRIDE,
    EVAL_SEED,
    REWARD_CLIP,
    TrainConfig,
    check_torch_threads,
    env_seed,
    resume_seed,
)
from formation_rl.evaluation import compare, env_fingerprint, episode_costs, verdict
from formation_rl.policy import live_policy
from formation_rl.tank import make_tanks

#: ``on_curve_point(agent_steps, costs)``: called with every learning-curve point (the
#: deterministic policy's episode costs on the curve seeds), e.g. to report to Ray Tune.
CurveHook = Callable[[int, np.ndarray], None]


# =============================================================================== envs, model
def gym_id(task: str) -> str:
    """The gymnasium id of a task (the centralised view)."""
    from formation_envs import GYM_IDS

    return next(k for k, v in GYM_IDS.items() if v == task)


def make_base_env(cfg: TrainConfig):
    """The learner-facing VecEnv before normalisation: the action map (and, centralised, a
    ``VecMonitor``; the shared env reports its formation episodes itself)."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    from formation_envs.sb3 import SharedPolicyVecEnv
    from formation_rl.wrappers import ResidualGymWrapper, ResidualVecEnv

    kw = cfg.env_args
    tank = (cfg.tank_capacity, cfg.tank_initial)  # passive mode's tanks (None: the defaults)
    if cfg.centralised:
        import gymnasium as gym

        def make_one():
            return ResidualGymWrapper(
                gym.make(gym_id(cfg.task), **kw),
                cfg.mode,
                cfg.residual_scale,
                cfg.augment,
                *tank,
                base=cfg.base,
                barrier=cfg.barrier,
            )

        return VecMonitor(DummyVecEnv([make_one for _ in range(cfg.n_envs)]))
    from formation_rl.stagger import StaggeredStarts

    shared = SharedPolicyVecEnv(cfg.task, cfg.n_envs, local_reward=cfg.local_reward, **kw)
    return ResidualVecEnv(
        StaggeredStarts(shared, cfg.base, cfg.barrier) if cfg.stagger else shared,
        cfg.mode,
        cfg.residual_scale,
        cfg.augment,
        *tank,
        base=cfg.base,
        barrier=cfg.barrier,
    )


def action_map_of(venv):
    """(action map, baseline controller) inside a train env (either route)."""
    from formation_rl.wrappers import ResidualVecEnv

    v = venv
    while hasattr(v, "venv"):
        if isinstance(v, ResidualVecEnv):
            return v.action_map, v.controller
        v = v.venv
    wrapper = v.envs[0]  # DummyVecEnv of ResidualGymWrapper
    return wrapper.action_map, wrapper.controller


def make_train_env(cfg: TrainConfig):
    """SB3's ``VecNormalize`` (action map(env)) (module docstring), with the algorithm's
    discount γ for the return R and the run's reward clip."""
    from stable_baselines3.common.vec_env import VecNormalize

    gamma = {**get_algorithm(cfg.algo).defaults, **cfg.hparams}["gamma"]
    clip = REWARD_CLIP if cfg.reward_clip is None else float(cfg.reward_clip)
    return VecNormalize(
        make_base_env(cfg), norm_obs=True, norm_reward=True, gamma=gamma, clip_reward=clip
    )


def seed_envs(venv, cfg: TrainConfig, seed: int) -> None:
    """Copy c of the next reset gets ``env_seed(seed) + c`` (``ENV_SEED_STRIDE · seed + c``)."""
    venv.seed(env_seed(seed))


def make_model(cfg: TrainConfig, venv, out: Path | None = None, **extra: Any):
    """A fresh SB3 model for the run (:meth:`TrainConfig.hyperparameters`), seeded: of the
    registry's class (:func:`~formation_rl.algorithms.algo_class`) with SB3 keyword arguments
    ``extra`` on top, logging to TensorBoard under ``out`` if given; with ``cfg.zero_init``
    its action output zeroed (:func:`~formation_rl.algorithms.zero_action_output`)."""
    import torch

    hp, policy_kwargs = cfg.hyperparameters()
    torch.manual_seed(cfg.seed)
    model = algo_class(cfg.algo)(
        "MlpPolicy",
        venv,
        seed=cfg.seed,
        device="cpu",
        verbose=0,
        tensorboard_log=None if out is None else str(out / runs.TB_DIR),
        policy_kwargs=policy_kwargs,
        **{**model_kwargs(hp, int(np.prod(venv.action_space.shape))), **extra},
    )
    if cfg.zero_init:
        zero_action_output(model)
    seed_envs(venv, cfg, cfg.seed)
    return model


# =============================================================================== validation
def validate_run(cfg: TrainConfig, out: Path, *, resume: bool, overwrite: bool = False) -> None:
    """Everything that can be checked before work starts (ValueError naming the argument or
    file; nothing is touched): a fresh run's ``out`` (:func:`~formation_rl.runs.check_fresh_out`),
    or a resumed run's checkpoint and target."""
    out = Path(out)
    runs.check_unlocked(out)
    if not resume:
        runs.check_fresh_out(out, overwrite)
        return
    saved = runs.read_run(out)
    runs.check_writable(out, "--resume")
    ckpt = runs.latest_checkpoint(out)
    if ckpt is None:
        raise ValueError(f"--resume: {out} has no complete checkpoint to resume from")
    steps = runs.read_checkpoint(ckpt, get_algorithm(cfg.algo).off_policy)["num_timesteps"]
    done = int(saved.get("num_timesteps", 0)) if saved.get("status") == "done" else None
    if done is not None and cfg.timesteps <= done:
        raise ValueError(
            f"--resume {out}: the run is finished at {done} agent-steps; a target of "
            f"{cfg.timesteps} would replace its final model with an older checkpoint; pass "
            f"--timesteps > {done} to train it further (from its newest checkpoint)"
        )
    if cfg.timesteps < steps:
        raise ValueError(
            f"--timesteps {cfg.timesteps} is below the {steps} agent-steps of {out}'s newest "
            "checkpoint"
        )


# =============================================================================== callback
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
            if self.bar is not None:
                self.bar.set_postfix_str("checkpoint and learning-curve point")
            self.tr.checkpoint(self.model)
            if self.bar is not None:
                self.bar.set_postfix_str("")

    def _on_step(self) -> bool:
        infos, dones = self.locals["infos"], self.locals["dones"]
        stride = self.tr.stride
        for k in np.flatnonzero(dones).tolist():
            ep = infos[k].get("episode")
            if ep is not None and k % stride == 0:  # one row per copy, not per agent
                self.tr.episodes.append((self.num_timesteps, -float(ep["r"]), int(ep["l"])))
        if self.bar is not None:  # SB3 ends on a whole rollout: never count past the target
            self.bar.update(max(0, min(self.num_timesteps, self.bar.total) - self.bar.n))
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
        self,
        cfg: TrainConfig,
        out: Path,
        *,
        progress: bool = True,
        stop_after: int | None = None,
        on_curve_point: CurveHook | None = None,
        finish_phases: int = 2,
    ) -> None:
        self.cfg, self.out = cfg, Path(out)
        self.finish_phases = finish_phases  # the phases after training (see :meth:`phase`)
        self.progress, self.stop_after = progress, stop_after
        self.on_curve_point = on_curve_point
        self.target = cfg.timesteps
        self.checkpoint_every = cfg.checkpoint_every or max(1, cfg.timesteps // 10)
        self.last_checkpoint = 0
        self.episodes: list[tuple[int, float, int]] = []
        self.train_seconds = 0.0  # accumulated over sessions: learning only
        self.eval_seconds = 0.0  # checkpoints and learning-curve evaluations
        self.baseline_curve: tuple[float, ...] | None = None  # env_fingerprint
        self._t0 = 0.0
        self.venv = self.model = None
        self._phases: Any = None

    def phase(self, name: str | None, total: int = 0) -> None:
        """Show the work after training (saves, plots, evaluations) as numbered phases on
        stderr: ``total`` (first call) phases in all; ``None`` closes the display."""
        if name is None:
            if self._phases is not None:
                self._phases.update(self._phases.total - self._phases.n)
                self._phases.close()
                self._phases = None
            return
        if self._phases is None:
            from tqdm import tqdm

            self._phases = tqdm(
                total=max(total, 1),
                desc=f"after training: {name}",
                disable=not self.progress,
                file=sys.stderr,
                bar_format="{desc} [{n_fmt}/{total_fmt} done, {elapsed}]",
            )
        elif self._phases.n < self._phases.total:
            self._phases.update(1)
        self._phases.set_description_str(f"after training: {name}")

    @property
    def stride(self) -> int:
        return 1 if self.cfg.centralised else self.venv.unwrapped.n_agents

    # ------------------------------------------------------------------ run.json
    def write_run(self, status: str, num_timesteps: int) -> None:
        amap, ctrl = action_map_of(self.venv)
        hp, policy_kwargs = self.cfg.hyperparameters()
        run = {
            "config": asdict(self.cfg),
            "env_args": self.cfg.env_args,
            "baseline_curve": list(self.baseline_curve or ()),
            "hyperparameters": {"algorithm": hp, "policy": policy_kwargs},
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
        runs.write_run(self.out, run)

    # ------------------------------------------------------------------ checkpoints
    def _elapsed(self) -> float:
        now = time.perf_counter()
        dt, self._t0 = now - self._t0, now
        return dt

    def checkpoint(self, model) -> None:
        """Save model, statistics, step count (+ replay buffer); append a learning-curve point."""
        self.train_seconds += self._elapsed()
        steps = int(model.num_timesteps)
        t = time.perf_counter()
        if self.cfg.curve_episodes:
            self.curve_point(model, steps)

        def save_files(tmp: Path) -> None:
            artifacts.save_model(model, tmp / runs.MODEL_FILE, self.cfg.algo)
            artifacts.save_vecnormalize(self.venv, tmp / runs.VECNORM_FILE)
            if get_algorithm(self.cfg.algo).off_policy:
                artifacts.save_replay_buffer(model, tmp / runs.REPLAY_FILE)
            self.flush_episodes()

        state = {
            "num_timesteps": steps,
            "train_seconds": self.train_seconds,
            "checkpoint_seconds": self.eval_seconds,
            "baseline_curve": list(self.baseline_curve),
            "config": asdict(self.cfg),
        }
        runs.save_checkpoint(self.out, steps, save_files, state)
        self.last_checkpoint = steps
        self.eval_seconds += time.perf_counter() - t
        self.write_run("running", steps)
        self._t0 = time.perf_counter()

    def curve_point(self, model, steps: int) -> None:
        """Deterministic cost of the current policy on ``curve_episodes`` fixed seeds."""
        amap, ctrl = action_map_of(self.venv)
        tanks = make_tanks(self.cfg.env_config(), amap)  # passive: fresh tanks per evaluation
        policy = live_policy(model, self.venv, amap, ctrl, self.cfg.centralised, tanks)
        c = episode_costs(policy, self.cfg, self.cfg.curve_episodes)
        model.logger.record("eval/cost_mean", float(c.mean()))
        model.logger.record("eval/baseline_cost_mean", self.baseline_curve[0])
        curves.append_eval_point(self.out, steps, c, self.baseline_curve)
        if self.on_curve_point is not None:
            self.on_curve_point(steps, c)

    def flush_episodes(self) -> None:
        curves.append_episodes(self.out, self.episodes)
        self.episodes = []

    # ------------------------------------------------------------------ build / resume
    def start(self, overwrite: bool = False) -> None:
        """A fresh run (``overwrite``: first remove what a previous run in ``out`` wrote)."""
        self.venv = make_train_env(self.cfg)
        self.model = make_model(self.cfg, self.venv, self.out)
        self.baseline_curve = tuple(env_fingerprint(self.cfg))
        if overwrite and self.out.is_dir():
            runs.clear_run(self.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.write_run("running", 0)
        self.reset_num_timesteps = True

    def resume(self) -> None:
        """Continue from the newest checkpoint (checked by :func:`validate_run`): the env and
        model rebuilt as :meth:`start` builds them, then the checkpoint's numbers copied in
        (:mod:`formation_rl.artifacts`; nothing is unpickled)."""
        ckpt = runs.latest_checkpoint(self.out)
        if ckpt is None:
            raise ValueError(f"--resume: {self.out} has no complete checkpoint to resume from")
        state = runs.read_checkpoint(ckpt, get_algorithm(self.cfg.algo).off_policy)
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
        curves.truncate_curves(self.out, steps)
        self.venv = make_train_env(self.cfg)
        vn_path, model_path = ckpt / runs.VECNORM_FILE, ckpt / runs.MODEL_FILE
        artifacts.apply_vecnormalize(self.venv, artifacts.read_vecnormalize(vn_path), vn_path)
        self.venv.training = True
        self.model = make_model(self.cfg, self.venv, self.out)
        artifacts.apply_model(
            self.model, artifacts.read_model(model_path), self.cfg.algo, model_path
        )
        if get_algorithm(self.cfg.algo).off_policy:
            artifacts.load_replay_buffer(self.model, ckpt / runs.REPLAY_FILE)
        fresh = resume_seed(self.cfg.seed, steps)  # new episodes after the restart: fresh, fixed
        self.model.set_random_seed(fresh)
        seed_envs(self.venv, self.cfg, fresh)
        self.reset_num_timesteps = False
        print(f"resuming {self.out} from {ckpt.name} ({steps} steps)", file=sys.stderr)

    # ------------------------------------------------------------------ learn
    def learn(self) -> bool:
        """Train up to the target; True if finished (False: stopped by ``stop_after``)."""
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
        self.phase("the final policy's learning-curve point and save", self.finish_phases)
        self.save_final(model)
        return True

    def save_final(self, model) -> None:
        """The final save (crash-safe, :mod:`formation_rl.runs`): a checkpoint of the final
        step (with the final policy's curve point), then its model and statistics copied to
        the run's top level one file at a time, then ``run.json`` with status ``"done"``."""
        if model.num_timesteps > self.last_checkpoint or runs.latest_checkpoint(self.out) is None:
            self.checkpoint(model)
        ckpt = runs.latest_checkpoint(self.out)
        for name in (runs.MODEL_FILE, runs.VECNORM_FILE):
            runs.atomic_copy(ckpt / name, self.out / name)
        self.write_run("done", model.num_timesteps)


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


# =============================================================================== run
def run(
    cfg: TrainConfig,
    out: Path,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    evaluate: bool = True,
    stop_after: int | None = None,
    on_curve_point: CurveHook | None = None,
    torch_threads: int | None = None,
) -> dict[str, Any]:
    """Train (or resume) one run, then optionally compare it with the baseline; returns
    ``run.json`` (with ``"comparison"`` rows when evaluated). ValueError before any work if
    :func:`validate_run` refuses or ``torch_threads`` is not a positive integer (default
    :data:`~formation_rl.config.TORCH_THREADS`; recorded in ``run.json``; results depend on it
    in the last bits). ``on_curve_point``: :data:`CurveHook`."""
    import torch

    out = Path(out)
    threads = check_torch_threads(torch_threads)
    validate_run(cfg, out, resume=resume, overwrite=overwrite)
    with runs.lock_run(out):  # one writer (RunLockedError for a second process)
        validate_run(cfg, out, resume=resume, overwrite=overwrite)  # as it is now, locked
        torch.set_num_threads(threads)
        tr = Trainer(
            cfg,
            out,
            progress=progress,
            stop_after=stop_after,
            on_curve_point=on_curve_point,
            # save, plot, and the evaluations of the baselines and the policy
            finish_phases=2 + (2 + len(_tuned_reference(cfg)) if evaluate else 0),
        )
        if resume:
            tr.resume()
        else:
            tr.start(overwrite)
        done = tr.learn()
        info = runs.read_run(out)
        if done:
            _finish(tr, info, evaluate)
        else:
            print(
                f"stopped at {info['num_timesteps']} steps; continue with "
                f"python train.py --resume {out}",
                file=sys.stderr,
            )
    return info


def _tuned_reference(cfg: TrainConfig) -> dict[str, str]:
    """``{"tuned baseline": "tuned"}`` where gains are tuned for the run's task and conditions
    (:mod:`baselines.tuned`): the law a learner must beat, beside the paper's."""
    from baselines.tuned import tuned_gains

    refs = {"paper baseline + barrier": "barrier"} if cfg.barrier else {}
    if cfg.preset is not None or set(cfg.env_kwargs) - (set(BARRIER_ENV) if cfg.barrier else set()):
        return refs  # the gains were tuned on the benchmark's random starts and episode length
    try:
        tuned_gains(cfg.task, cfg.conditions or "nominal")
    except ValueError:
        return refs
    return {"tuned baseline": "tuned", **refs}


def _finish(tr: Trainer, info: dict[str, Any], evaluate: bool) -> None:
    """The finished run's curves and (``evaluate``) its comparison with the baseline: a verdict
    line and the run directory printed, the full table written to ``evaluation.md``/``.csv``
    and added to ``info``."""
    cfg, out = tr.cfg, tr.out
    tr.phase("learning-curve plot")
    curves.plot_curves(out)
    if evaluate:
        from baselines.metrics import markdown_table, write_csv

        label = f"{cfg.algo} {cfg.mode}"
        policies = {"paper baseline": "baseline", **_tuned_reference(cfg), label: str(out)}
        rows, csv_rows, per_episode = compare(
            out,
            cfg,
            cfg.eval_episodes,
            policies,
            on_policy=lambda name: tr.phase(f"evaluating {name} on {cfg.eval_episodes} episodes"),
        )
        tr.phase(None)
        lines = [
            verdict(label, per_episode[label], ref, per_episode[ref])
            for ref in policies
            if ref != label
        ]
        head = (
            f"{cfg.name}: {info['num_timesteps']} agent-steps in "
            f"{info['train_seconds']:.0f} s ({info['steps_per_second']:.0f} steps/s); "
            f"{cfg.eval_episodes} episodes, seeds {EVAL_SEED}…\n\n" + "\n".join(lines) + "\n\n"
        )
        runs.atomic_write(out / runs.EVALUATION_MD, head + markdown_table(rows))
        tmp = out / f".{runs.EVALUATION_CSV}.tmp"
        write_csv(tmp, csv_rows)
        os.replace(tmp, out / runs.EVALUATION_CSV)
        for line in lines:
            print(f"verdict: {line}")
        print(f"run directory: {out} (evaluation.md: every metric of every policy)")
        info["comparison"] = csv_rows
    tr.phase(None)

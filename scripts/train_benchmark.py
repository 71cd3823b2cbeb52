"""Training speed: where an end-to-end ``train.py`` run spends its time, against references.

Measured in one run of this script, on this machine:

1. **import**: wall time of a fresh interpreter importing torch, stable-baselines3 and the
   project (``python -c "import torch, stable_baselines3, formation_rl.trainer, baselines"``);
2. **small run**: wall time of ``python train.py --timesteps 2048`` (fresh interpreter, every
   other default kept: training, final comparison, plots); the goal is ≤ 4 × the import;
3. **CartPole reference**: SB3's own PPO on ``CartPole-v1`` with train.py's PPO
   hyperparameters (``--cartpole-envs`` 32 envs × n_steps 400 = a rollout of 12,800 steps as
   at train.py's 8 copies × 4 agents, batch 1280, 5 epochs, 64 × 64, same torch threads);
4. **residual PPO**: :func:`formation_rl.trainer.run` at ``train.py``'s defaults except the
   budget (``--timesteps``), in this process, with every phase timed from outside by wrapping
   SB3's and the project's methods (SB3 itself is unchanged). Each wrapped call counts its own
   time minus that of the wrapped calls inside it; an evaluation counts everything inside it.

Phases: setup (building the env and the model, once), warm-up (the staggered starts' episode
of baseline steps at the first reset, once), env step (``SharedPolicyVecEnv.step_wait``/
``reset``), baseline (``PassivityController.batch`` during training), action map
(``ResidualVecEnv``'s own share of its ``step_async``/``step_wait``: the residual force and the
learner's observation), policy forward (``policy.forward`` and ``predict_values`` during
collection), normalisation (``VecNormalize``'s own share of its ``step_wait``/``reset``),
buffer (``RolloutBuffer.add`` and ``compute_returns_and_advantage``), update (``PPO.train``),
evaluation (curve points, the env fingerprint, the final comparison), checkpoints, plots, and
"other" (the rest: SB3's collection loop's own lines, callbacks, ``run.json``). Collection is
env step, baseline, action map, policy forward, normalisation, buffer and other.

Run:  python scripts/train_benchmark.py [--timesteps 256000] [--n-envs B] [--hp KEY=VALUE]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
IMPORTS = "import torch, stable_baselines3, formation_rl.trainer, baselines"
PHASES = (
    "setup",
    "warm-up",
    "env step",
    "baseline",
    "action map",
    "policy forward",
    "normalisation",
    "buffer",
    "update",
    "evaluation",
    "checkpoints",
    "plots",
    "other",
)
COLLECTION = (
    "env step",
    "baseline",
    "action map",
    "policy forward",
    "normalisation",
    "buffer",
    "other",
)


class PhaseTimer:
    """Exclusive wall time per phase of wrapped callables (nested wrapped calls are
    subtracted from their caller; inside an absorbing phase nothing else is timed)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self._children: list[float] = []
        self._absorbing = 0
        self._undo: list[tuple[Any, str, Any]] = []

    def wrap(self, owner: Any, attr: str, phase: str, absorb: bool = False) -> None:
        original = getattr(owner, attr)

        def timed(*args: Any, **kwargs: Any) -> Any:
            if self._absorbing:
                return original(*args, **kwargs)
            self._absorbing += absorb
            self._children.append(0.0)
            t0 = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                dt = time.perf_counter() - t0
                self._absorbing -= absorb
                self.seconds[phase] += dt - self._children.pop()
                if self._children:
                    self._children[-1] += dt

        self._undo.append((owner, attr, vars(owner).get(attr)))
        setattr(owner, attr, timed)

    def restore(self) -> None:
        for owner, attr, original in reversed(self._undo):
            if original is None:
                delattr(owner, attr)
            else:
                setattr(owner, attr, original)
        self._undo.clear()


def instrument(timer: PhaseTimer) -> None:
    """Wrap the methods of every phase (module docstring)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.buffers import RolloutBuffer
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.vec_env import VecNormalize

    from baselines.passivity import PassivityController
    from formation_envs.sb3 import SharedPolicyVecEnv
    from formation_rl import curves, runs, trainer
    from formation_rl.stagger import StaggeredStarts
    from formation_rl.wrappers import ResidualVecEnv

    timer.wrap(trainer, "make_train_env", "setup", absorb=True)
    timer.wrap(trainer, "make_model", "setup", absorb=True)
    timer.wrap(StaggeredStarts, "reset", "warm-up", absorb=True)
    timer.wrap(VecNormalize, "step_wait", "normalisation")
    timer.wrap(VecNormalize, "reset", "normalisation")
    timer.wrap(SharedPolicyVecEnv, "step_wait", "env step")
    timer.wrap(SharedPolicyVecEnv, "reset", "env step")
    timer.wrap(ResidualVecEnv, "step_async", "action map")
    timer.wrap(ResidualVecEnv, "step_wait", "action map")
    timer.wrap(PassivityController, "batch", "baseline")
    timer.wrap(ActorCriticPolicy, "forward", "policy forward")
    timer.wrap(ActorCriticPolicy, "predict_values", "policy forward")
    timer.wrap(RolloutBuffer, "add", "buffer")
    timer.wrap(RolloutBuffer, "compute_returns_and_advantage", "buffer")
    timer.wrap(PPO, "train", "update", absorb=True)
    timer.wrap(trainer.Trainer, "curve_point", "evaluation", absorb=True)
    timer.wrap(trainer, "env_fingerprint", "evaluation", absorb=True)
    timer.wrap(trainer, "compare", "evaluation", absorb=True)
    timer.wrap(runs, "save_checkpoint", "checkpoints", absorb=True)
    timer.wrap(curves, "plot_curves", "plots", absorb=True)


def wall(cmd: list[str]) -> float:
    """Wall time (s) of a subprocess run from the project root (it must succeed)."""
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    return time.perf_counter() - t0


def cartpole_rate(steps: int, threads: int, n_envs: int = 32) -> float:
    """Steps/s of SB3 PPO on CartPole-v1 (``n_envs`` envs, n_steps 400, batch 1280, 5 epochs,
    64 × 64; 32 envs: a rollout of 12,800 steps, as the old residual defaults')."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    torch.set_num_threads(threads)
    venv = make_vec_env("CartPole-v1", n_envs=n_envs, seed=0)
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=400,
        batch_size=1280,
        n_epochs=5,
        policy_kwargs={"net_arch": [64, 64]},
        seed=0,
        device="cpu",
        verbose=0,
    )
    t0 = time.perf_counter()
    model.learn(steps)
    return model.num_timesteps / (time.perf_counter() - t0)


def residual_run(out: Path, torch_threads: int | None = None, **config: Any) -> dict[str, Any]:
    """One instrumented :func:`formation_rl.trainer.run` at the defaults but ``config``
    (:class:`~formation_rl.config.TrainConfig` fields); ``torch_threads``: as
    ``train.py --torch-threads``."""
    from formation_rl.config import TrainConfig
    from formation_rl.trainer import run

    cfg = TrainConfig(**config)
    timer = PhaseTimer()
    instrument(timer)
    try:
        t0 = time.perf_counter()
        info = run(cfg, out, progress=False, torch_threads=torch_threads)
        total = time.perf_counter() - t0
    finally:
        timer.restore()
    seconds = dict(timer.seconds)
    seconds["other"] = total - sum(seconds.values())
    return {"info": info, "total": total, "seconds": seconds}


def report(res: dict[str, Any], cartpole: float, imports: float | None, small: float | None) -> str:
    """The Markdown report (docs/training_speed.md quotes it)."""
    info, total, sec = res["info"], res["total"], res["seconds"]
    steps = int(info["num_timesteps"])
    hp = info["hyperparameters"]
    learn = total - sec.get("evaluation", 0.0) - sec.get("plots", 0.0)
    rate_learn, rate_total = steps / learn, steps / total
    from formation_rl.config import LOCAL_REWARD, N_ENVS

    cfg = info["config"]
    changed = [f"--n-envs {cfg['n_envs']}"] if cfg["n_envs"] != N_ENVS else []
    if not cfg["stagger"]:
        changed.append("--no-stagger")
    if cfg["local_reward"] != LOCAL_REWARD:
        changed.append(f"--local-reward {cfg['local_reward']:g}")
    changed += [f"--hp {k}={v}" for k, v in cfg["hparams"].items()]
    lines = [
        f"residual PPO, train.py defaults{' but ' + ' '.join(changed) if changed else ''}, "
        f"{steps:,} agent-steps ({cfg['n_envs']} copies, torch threads {info['torch_threads']}):",
        f"- end to end (build, train, checkpoints, final comparison, plots): {total:.1f} s, "
        f"**{rate_total:,.0f} agent-steps/s**",
        f"- training alone (without evaluations and plots): {learn:.1f} s, "
        f"{rate_learn:,.0f} agent-steps/s",
        f"- SB3 PPO on CartPole-v1 (same run, same hyperparameters): {cartpole:,.0f} steps/s; "
        "ratio end to end "
        f"**{rate_total / cartpole:.1f}×** (training alone {rate_learn / cartpole:.1f}×)",
        f"- hyperparameters: {hp['algorithm']}, policy {hp['policy']}",
        "",
        "| phase | seconds | share |",
        "|---|---|---|",
    ]
    lines += [f"| {p} | {sec.get(p, 0.0):.2f} | {sec.get(p, 0.0) / total:.0%} |" for p in PHASES]
    coll = sum(sec.get(p, 0.0) for p in COLLECTION)
    update = sec.get("update", 0.0)
    epochs = hp["algorithm"].get("n_epochs", 1)
    lines += [
        f"| **total** | {total:.2f} | 100% |",
        "",
        f"- update {update / learn:.0%} of the training time; collection ({', '.join(COLLECTION)}) "
        f"{coll / learn:.0%} of the training time, {coll / total:.0%} of the end-to-end time",
        f"- the update alone: {steps:,} agent-steps × {epochs} epochs in {update:.2f} s, a cap of "
        f"{steps / max(update, 1e-9):,.0f} agent-steps/s however fast collection gets",
    ]
    if imports is not None and small is not None:
        lines.append(f"- import torch + SB3 + project: {imports:.2f} s")
        lines.append(
            f"- `train.py --timesteps 2048`: {small:.2f} s = **{small / imports:.1f}×** the import"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--timesteps", type=int, default=256_000, help="residual PPO budget")
    p.add_argument("--cartpole-steps", type=int, default=51_200, help="CartPole PPO budget")
    p.add_argument("--cartpole-envs", type=int, default=32, help="CartPole envs (DummyVecEnv)")
    p.add_argument(
        "--no-subprocesses",
        action="store_true",
        help="skip the fresh interpreters (the import and the 2048-step train.py)",
    )
    p.add_argument(
        "--hp", action="append", default=[], metavar="KEY=VALUE", help="as train.py --hp"
    )
    p.add_argument("--n-envs", type=int, default=None, help="as train.py (default: its own)")
    p.add_argument(
        "--stagger", action=argparse.BooleanOptionalAction, default=None, help="as train.py"
    )
    p.add_argument("--local-reward", type=float, default=None, help="as train.py")
    p.add_argument("--max-steps", type=int, default=None, help="episode length (smoke tests)")
    p.add_argument("--torch-threads", type=int, default=None, help="as train.py")
    p.add_argument(
        "--compare-threads",
        type=int,
        default=None,
        metavar="K",
        help="also train the same run with K torch threads",
    )
    p.add_argument("--eval-episodes", type=int, default=None, help="as train.py")
    args = p.parse_args(argv)
    if min(args.timesteps, args.cartpole_steps, args.cartpole_envs) < 1:
        p.error("--timesteps, --cartpole-steps and --cartpole-envs must be positive")
    for flag in ("torch_threads", "compare_threads"):
        if getattr(args, flag) is not None and getattr(args, flag) < 1:
            p.error(f"--{flag.replace('_', '-')} must be a positive integer")
    from formation_rl.cli import hparams_from_args
    from formation_rl.config import TrainConfig

    config: dict[str, Any] = {"timesteps": args.timesteps}
    for key in ("n_envs", "stagger", "local_reward"):
        if getattr(args, key) is not None:
            config[key] = getattr(args, key)
    if args.eval_episodes is not None:
        config["eval_episodes"] = config["curve_episodes"] = args.eval_episodes
    if args.max_steps is not None:
        config["env_kwargs"] = {"max_steps": args.max_steps}
    try:
        config["hparams"] = hparams_from_args(args.hp)
        TrainConfig(**config)  # every argument checked before any work
    except ValueError as exc:
        p.error(str(exc))
    py = sys.executable
    imports = small = None
    with tempfile.TemporaryDirectory() as tmp:
        if not args.no_subprocesses:
            imports = min(wall([py, "-c", IMPORTS]) for _ in range(2))
            small = wall(
                [py, "train.py", "--timesteps", "2048", "--no-progress", "--out", f"{tmp}/small"]
            )
        res = residual_run(Path(tmp) / "main", torch_threads=args.torch_threads, **config)
        variants = []
        if args.compare_threads is not None:
            label = f"with {args.compare_threads} torch threads"
            run_ = residual_run(Path(tmp) / "t", torch_threads=args.compare_threads, **config)
            variants.append((label, run_))
    cartpole = cartpole_rate(args.cartpole_steps, res["info"]["torch_threads"], args.cartpole_envs)
    print(report(res, cartpole, imports, small))
    for label, other in variants:
        print(variant_line(label, res, other))
    return {**res, "cartpole": cartpole, "imports": imports, "small": small, "variants": variants}


def variant_line(label: str, base: dict[str, Any], other: dict[str, Any]) -> str:
    """The same run again, ``other``, against ``base``: collection and update times (the
    one-time setup is left out: a later run in the process does not pay its imports again) and
    whether the final comparisons agree (``--compare-threads``)."""

    def parts(r: dict[str, Any]) -> tuple[float, float]:
        return sum(r["seconds"].get(p, 0.0) for p in COLLECTION), r["seconds"].get("update", 0.0)

    (c0, u0), (c1, u1) = parts(base), parts(other)
    same = base["info"]["comparison"] == other["info"]["comparison"]
    return (
        f"- the same run {label}: collection {c1:.2f} s, update {u1:.2f} s, together "
        f"{c1 + u1:.2f} s, against {c0:.2f} s, {u0:.2f} s and {c0 + u0:.2f} s above "
        f"({c1 / c0:.2f}×, {u1 / u0:.2f}×, {(c1 + u1) / (c0 + u0):.2f}×); final comparison "
        f"{'identical' if same else 'different'}"
    )


if __name__ == "__main__":
    main()

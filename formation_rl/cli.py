"""The ``train.py`` command line: parser, config from arguments, resume checks, ``main``.

Every argument is validated before any work is done: a bad value, an ``--out`` that is a file
or already holds a run (without ``--overwrite``), or a ``--resume`` whose checkpoint is missing
or corrupt, or whose flags contradict the saved run, is ``error: …`` (exit status 2) naming
the argument or file, with nothing created on disk. A failure once work has started (another
process writing the run, a full disk) is ``error: …`` with exit status 2 too (:func:`fail`).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any, NoReturn

from formation_rl.action_maps import MODES
from formation_rl.algorithms import ALGOS
from formation_rl.baseline import BASES
from formation_rl.config import (
    CURVE_EPISODES,
    EVAL_EPISODES,
    LOCAL_REWARD,
    MAIN_ALGO,
    MAIN_CONDITIONS,
    MAIN_TASK,
    MAIN_TIMESTEPS,
    N_ENVS,
    N_ENVS_CENTRALISED,
    REWARD_CLIP,
    ROLLOUT_COPIES,
    TrainConfig,
    check_torch_threads,
)
from formation_rl.runs import EVALUATION_MD, default_run_dir, is_run_dir, read_run

#: Flags that define a run: (flag, TrainConfig field, default). ``None`` in the parsed
#: arguments means "not given", so ``--resume`` can tell a conflicting value from a default.
CONFIG_FLAGS: tuple[tuple[str, str, Any], ...] = (
    ("--task", "task", MAIN_TASK),
    ("--conditions", "conditions", MAIN_CONDITIONS),
    ("--algo", "algo", MAIN_ALGO),
    ("--mode", "mode", "residual"),
    ("--seed", "seed", 0),
    ("--n-envs", "n_envs", None),
    ("--centralised", "centralised", False),
    ("--augment", "augment", False),
    ("--base", "base", "paper"),
    ("--zero-init", "zero_init", False),
    ("--barrier", "barrier", False),
    ("--stagger", "stagger", None),
    ("--residual-scale", "residual_scale", None),
    ("--tank-capacity", "tank_capacity", None),
    ("--tank-initial", "tank_initial", None),
    ("--reward-clip", "reward_clip", None),
    ("--local-reward", "local_reward", None),
    ("--reward", "reward", None),
    ("--preset", "preset", None),
    ("--checkpoint-every", "checkpoint_every", None),
    ("--eval-episodes", "eval_episodes", EVAL_EPISODES),
    ("--curve-episodes", "curve_episodes", CURVE_EPISODES),
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python train.py",
        description="Train residual/pure RL formation controllers (stable-baselines3: "
        f"{', '.join(a.upper() for a in ALGOS)}); with no arguments, the main job (residual "
        "PPO, distance task, 'hard' conditions, ~3 min on an idle 2-core CPU).",
    )
    p.add_argument("--task", default=None, help=f"task name (default: {MAIN_TASK})")
    p.add_argument(
        "--conditions",
        default=None,
        help="benchmark condition bundle (nominal, saturated, mismatch, noisy, hard, …) or "
        f"'none' (default: {MAIN_CONDITIONS})",
    )
    p.add_argument("--algo", choices=ALGOS, default=None, help=f"algorithm (default: {MAIN_ALGO})")
    p.add_argument(
        "--mode",
        choices=MODES,
        default=None,
        help="residual: baseline + σ_res·a; pure: σ_pure·a; passive: the residual scaled to "
        "fit each agent's energy tank, which it observes (formation_rl.action_maps, "
        "formation_rl.tank; default: residual)",
    )
    p.add_argument(
        "--timesteps",
        type=int,
        default=None,
        help=f"total agent-steps (default {MAIN_TIMESTEPS}: ≈ 3 min); with --resume, a new "
        "total above the run's current count",
    )
    p.add_argument("--seed", type=int, default=None, help="seed k (default: 0)")
    p.add_argument(
        "--n-envs",
        type=int,
        default=None,
        help=f"formation copies stepped together (default: {N_ENVS}; {N_ENVS_CENTRALISED} with "
        "--centralised)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="run directory (default runs/<task>-<conditions>-<algo>-<mode>-seed<k>)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the run already in --out (otherwise that is an error)",
    )
    p.add_argument(
        "--resume",
        type=Path,
        default=None,
        help="continue the run in this directory from its newest checkpoint, with its saved "
        "configuration (other run-defining flags must match it)",
    )
    p.add_argument(
        "--centralised",
        action="store_true",
        default=None,
        help="one policy on the joint observation (gymnasium view) instead of parameter sharing",
    )
    p.add_argument(
        "--augment",
        action="store_true",
        default=None,
        help="append the baseline force u^base_i to the learner's observation",
    )
    p.add_argument(
        "--base",
        choices=BASES,
        default=None,
        help="gains of the baseline u^base the residual and passive modes add their action to: "
        "the paper's, or those tuned for the task and conditions (baselines.tuned; default: "
        "paper)",
    )
    p.add_argument(
        "--barrier",
        action="store_true",
        default=None,
        help="add the collision barrier (docs/theory.md §11) to the law the residual and passive "
        "modes rest on; the envs end episodes at a collision of any two agents and give every "
        "agent neighbour slots",
    )
    p.add_argument(
        "--zero-init",
        action="store_true",
        default=None,
        help="zero the policy's action output layer, so the untrained policy's mean action is 0 "
        "(residual: exactly u^base)",
    )
    p.add_argument(
        "--stagger",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="start the formation copies at spread episode phases (formation_rl.stagger), so "
        f"that PPO's rollout can be shorter than an episode ({ROLLOUT_COPIES} episodes' worth "
        "of steps over all copies); default on with parameter sharing, --no-stagger: copies "
        "start together and a rollout is one episode per copy",
    )
    p.add_argument(
        "--residual-scale",
        type=float,
        default=None,
        help="σ (N) of the action map (default: formation_rl.action_maps.default_scales)",
    )
    p.add_argument(
        "--tank-capacity",
        type=float,
        default=None,
        help="--mode passive: tank capacity T_max per agent, J (default: formation_rl.tank)",
    )
    p.add_argument(
        "--tank-initial",
        type=float,
        default=None,
        help="--mode passive: initial tank level T_0 per agent, J (default: formation_rl.tank)",
    )
    p.add_argument(
        "--reward-clip",
        type=float,
        default=None,
        help="VecNormalize's bound on a normalised reward |r/σ_R| (default: SB3's "
        f"{REWARD_CLIP:g}); it also bounds a collision's rest-of-horizon charge as the learner "
        "sees it (scripts/termination_scale.py)",
    )
    p.add_argument(
        "--local-reward",
        type=float,
        default=None,
        help="β in [0, 1]: each agent's training reward mixes in its own share of the cost "
        "(formation_envs.cost_shares; evaluation stays on the team cost); default "
        f"{LOCAL_REWARD:g}, 0 with --centralised; 0 is the shared reward",
    )
    p.add_argument(
        "--reward",
        default=None,
        help="training reward (formation_envs reward=, docs/theory.md §12): 'log' (bounded, "
        "ends on divergence) or 'cost' (the honest −dt·c_k); default 'log' with --mode pure, "
        "'cost' otherwise; evaluation always measures the honest cost",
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
        default=None,
        help=f"seeded episodes of the final comparison (default: {EVAL_EPISODES})",
    )
    p.add_argument(
        "--curve-episodes",
        type=int,
        default=None,
        help=f"seeded episodes per learning-curve point (default: {CURVE_EPISODES})",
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
        "--torch-threads",
        type=int,
        default=None,
        help="torch threads of training (default: 1; on an idle machine a second thread makes "
        "the update faster, on a busy one several times slower: docs/training_speed.md)",
    )
    p.add_argument(
        "--stop-after",
        type=int,
        default=None,
        help="stop as if killed once this many agent-steps are done (no final "
        "save; for testing --resume)",
    )
    return p


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def _hp_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def hparams_from_args(items: Sequence[str]) -> dict[str, Any]:
    """``--hp KEY=VALUE`` items as a dict (values parsed as JSON, else kept as text)."""
    hp = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--hp expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        hp[k.strip()] = _hp_value(v)
    return hp


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The :class:`TrainConfig` of a fresh run (ValueError naming a bad argument)."""
    values = {
        field: default if getattr(args, field) is None else getattr(args, field)
        for _, field, default in CONFIG_FLAGS
    }
    if values["conditions"] == "none":
        values["conditions"] = None
    env_kwargs = {} if args.max_steps is None else {"max_steps": args.max_steps}
    return TrainConfig(
        **values,
        timesteps=MAIN_TIMESTEPS if args.timesteps is None else args.timesteps,
        hparams=hparams_from_args(args.hp),
        env_kwargs=env_kwargs,
    )


def resume_config(args: argparse.Namespace) -> TrainConfig:
    """The saved configuration of ``--resume DIR`` with the new ``--timesteps``; ValueError if
    another run-defining flag contradicts it."""
    cfg = TrainConfig.from_dict(read_run(args.resume)["config"])
    if args.out is not None and Path(args.out).resolve() != Path(args.resume).resolve():
        raise ValueError(f"--out {args.out} conflicts with --resume {args.resume} (same run)")
    if args.overwrite:
        raise ValueError("--overwrite cannot be combined with --resume")
    given: list[tuple[str, Any, Any]] = []
    for flag, field, _ in CONFIG_FLAGS:
        v = getattr(args, field)
        if field == "conditions" and v == "none":
            given.append((flag, None, cfg.conditions))
        elif v is not None:
            given.append((flag, v, getattr(cfg, field)))
    if args.hp:
        given.append(("--hp", hparams_from_args(args.hp), cfg.hparams))
    if args.max_steps is not None:
        given.append(("--max-steps", args.max_steps, cfg.env_kwargs.get("max_steps")))
    for flag, new, saved in given:
        if new != saved:
            raise ValueError(
                f"{flag} {new!r} conflicts with the resumed run {args.resume} ({saved!r}); "
                "--resume continues the saved configuration: drop the flag"
            )
    if args.timesteps is not None:
        cfg = TrainConfig.from_dict({**asdict(cfg), "timesteps": args.timesteps})
    return cfg


def finished_run(out: Path, cfg: TrainConfig) -> dict[str, Any] | None:
    """The ``run.json`` of ``out`` if it holds a finished run of exactly ``cfg``, else None."""
    if not is_run_dir(out):
        return None
    try:
        run = read_run(out)
        same = TrainConfig.from_dict(run["config"]) == cfg
    except (ValueError, TypeError, KeyError):
        return None
    return run if same and run.get("status") == "done" else None


def free_run_dir(name: str) -> Path:
    """``runs/<name>``, or ``runs/<name>-2``, ``-3``, … : the first that holds no run yet."""
    out, k = default_run_dir(name), 1
    while out.exists():
        k += 1
        out = default_run_dir(f"{name}-{k}")
    if k > 1:
        print(f"{default_run_dir(name)} holds another run; training into {out}", file=sys.stderr)
    return out


def report_finished(out: Path, run: dict[str, Any]) -> dict[str, Any]:
    """Say what the finished run in ``out`` found (its evaluation's verdict), without training."""
    print(f"{out} already holds this run, finished at {run.get('num_timesteps')} agent-steps")
    evaluation = out / EVALUATION_MD
    lines = evaluation.read_text().splitlines() if evaluation.is_file() else []
    found = [line for line in lines[1:4] if line.strip() and not line.startswith("|")]
    if found:
        print(f"verdict: {found[0]}")
    print(
        f"run directory: {out} (train it again with --overwrite, or another one with --seed "
        f"{run['config'].get('seed', 0) + 1})"
    )
    return run


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """CLI entry point; returns the run's ``run.json`` (plus the comparison when evaluated)."""
    from formation_rl.trainer import run, validate_run

    parser = build_parser()
    args = parser.parse_args(argv)
    resume = args.resume is not None
    try:
        if args.stop_after is not None and args.stop_after < 1:
            raise ValueError(f"--stop-after must be a positive integer, got {args.stop_after}")
        check_torch_threads(args.torch_threads)
        if resume:
            cfg, out = resume_config(args), args.resume
        else:
            cfg = config_from_args(args)
            out = args.out
            if out is None:  # the default directory: report an earlier run, or take a fresh one
                earlier = finished_run(default_run_dir(cfg.name), cfg)
                if earlier is not None and not args.overwrite:
                    return report_finished(default_run_dir(cfg.name), earlier)
                out = default_run_dir(cfg.name) if args.overwrite else free_run_dir(cfg.name)
        validate_run(cfg, out, resume=resume, overwrite=args.overwrite)
    except ValueError as exc:
        parser.error(str(exc))
    try:
        return run(
            cfg,
            out,
            resume=resume,
            overwrite=args.overwrite,
            progress=not args.no_progress,
            evaluate=not args.no_eval,
            stop_after=args.stop_after,
            torch_threads=args.torch_threads,
        )
    except (ValueError, OSError) as exc:  # e.g. another writer, a full disk: no traceback
        fail(exc)


def fail(exc: BaseException) -> NoReturn:
    """``error: …`` on stderr and exit status 2 (a problem found once work has started)."""
    import sys

    text = f"{exc.filename}: {exc.strerror}" if isinstance(exc, OSError) and exc.filename else exc
    print(f"error: {text}", file=sys.stderr)
    raise SystemExit(2)

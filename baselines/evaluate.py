"""Evaluate a policy on formation tasks: K seeded episodes → a mean ± std metrics table.

Usage::

    python -m baselines.evaluate --task distance --preset paper --episodes 10 --seed 0
    python -m baselines.evaluate --task all --episodes 20 --conditions nominal saturated \\
        --out results/eval --render episode.gif
    formation-evaluate ...            # the same, as an installed console script

Episode k of a (task, conditions) pair is ``reset(seed=S + k)``, all episodes stepped together
in one batched engine (:func:`baselines.rollout.rollout`, which also documents the policy
protocol); the metrics are those of :mod:`baselines.metrics` (the table's columns: cost, final
and last-quarter errors, success against the conditions' tolerance, termination rate, …; the
per-episode CSV also says which episodes were terminated). ``--preset random`` (the
default) starts from the task's random initial distribution; ``--preset paper`` (or
``paper_line`` for displacement) is the paper's example. ``--conditions NAME ...`` passes
``conditions=NAME`` to the env constructor (the benchmark condition bundles of issue 4).
Policies are named by :func:`load_policy`. Bad arguments (unknown names, ``--episodes`` < 1,
an unreadable, corrupt or mismatched run directory, ``--out``/``--render`` paths that cannot
be written) stop with ``error: …`` and exit status 2 before any episode runs.

Loading a run directory executes nothing from it (:mod:`formation_rl.policy`); SB3's pickled
files of older runs are loaded only with ``--unsafe-pickle`` (a pickle can run any code).
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from baselines.metrics import (
    EpisodeMetrics,
    episode_metrics,
    markdown_table,
    metrics_row,
    summarise,
    summary_cells,
    write_csv,
)
from baselines.optimal import ExactLQR, LinearisedLQR
from baselines.passivity import PassivityController
from baselines.rollout import rollout
from baselines.tuned import tuned_controller
from formation_envs.config import COLLISION_RULES
from formation_envs.seeding import check_seed
from formation_envs.tasks import TASKS

#: Episodes stepped at once in one batched engine (one policy call per step); more are chunked.
#: Per-episode results do not depend on it for the baseline; 32 keeps a trained policy's
#: network batches the shape the former lockstep evaluation gave it.
BATCH = 32
#: At most this many frames in a rendered episode (frames are subsampled evenly).
MAX_FRAMES = 150

#: Policy name → constructor ``f(env) -> policy``. Extend this table for new policy kinds.
POLICIES: dict[str, Callable[[Any], Any]] = {
    # the paper's controller, clipped to the action space so any condition's bounds hold
    "baseline": lambda env: PassivityController(env, saturate=True),
    # the paper's law with the collision barrier (docs/theory.md §11; needs neighbours=k)
    "barrier": lambda env: PassivityController(env, saturate=True, barrier=True),
    # the same law with the gains tuned for the env's task and benchmark conditions
    "tuned": tuned_controller,
    # centralised full-state references (docs/references.md): exact on displacement/nominal
    "lqr": ExactLQR,
    "tvlqr": LinearisedLQR,
}


def load_policy(spec: str, env, allow_pickle: bool = False) -> Any:
    """The policy named by ``spec`` for ``env`` (the protocol of :mod:`baselines.rollout`).

    ``"baseline"``: :class:`~baselines.PassivityController` (paper gains, clipped to the
    action space). A directory written by ``train.py`` (with ``run.json``): the trained policy,
    :func:`formation_rl.policy.load_run_policy` (imported only then: it needs the ``rl``
    extra, stable-baselines3 and torch; ``allow_pickle``: SB3's pickled files of older runs,
    which can run code). Other kinds are registered in :data:`POLICIES`.
    """
    if spec in POLICIES:
        return POLICIES[spec](env)
    check_run_dir(spec)
    from formation_rl.runs import is_run_dir  # stdlib only: no torch until a run is named

    if is_run_dir(spec):  # a saved train.py run
        from formation_rl.policy import load_run_policy

        try:
            return load_run_policy(spec, env, allow_pickle=allow_pickle)
        except ModuleNotFoundError as exc:
            raise ValueError(
                f"--policy {spec} is a training run; loading it needs the 'rl' extra "
                f"(pip install 'formation-envs[rl]'): {exc}"
            ) from None
    raise ValueError(
        f"unknown policy {spec!r}: known policies are {sorted(POLICIES)} "
        "or a run directory written by train.py (containing run.json)"
    )


def make_env(task: str, preset: str | None, conditions: Any = None, **kwargs: Any):
    """``formation_envs.<task>_v0.parallel_env(preset=..., [conditions=...], **kwargs)``.

    ``conditions``: a benchmark name (or anything the envs' ``conditions=`` accepts); ``None``
    passes nothing.
    """
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; choose from {sorted(TASKS)} or 'all'")
    module = importlib.import_module(f"formation_envs.{task}_v0")
    if conditions is not None:
        kwargs["conditions"] = conditions
    try:
        return module.parallel_env(preset=preset, **kwargs)
    except TypeError as exc:
        if conditions is not None and "conditions" in str(exc):
            raise ValueError(
                f"--conditions {conditions!r}: this version of formation_envs has no "
                "conditions= option on its environments yet (benchmark conditions, issue 4)"
            ) from exc
        raise


def evaluate(
    task: str,
    preset: str | None,
    *,
    episodes: int,
    seed: int,
    policy: str = "baseline",
    conditions: str | None = None,
    env_kwargs: dict[str, Any] | None = None,
    progress: Any = None,
    allow_pickle: bool = False,
) -> list[EpisodeMetrics]:
    """Metrics of ``episodes`` seeded episodes (seeds ``seed`` … ``seed + episodes − 1``),
    stepped :data:`BATCH` at a time in one batched engine (:func:`baselines.rollout.rollout`)."""
    check_episodes(episodes)
    env = make_env(task, preset, conditions, **dict(env_kwargs or {}))
    pol = load_policy(policy, env, allow_pickle)
    seeds = range(seed, seed + int(episodes))
    traces = rollout(env, pol, seeds, max_batch=BATCH, progress=progress)
    env.close()
    return [episode_metrics(t) for t in traces]


def check_episodes(episodes: Any) -> int:
    """``episodes`` as a positive int (ValueError naming ``episodes`` otherwise)."""
    try:
        ok = not isinstance(episodes, bool) and int(episodes) == episodes and episodes >= 1
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    return int(episodes)


def check_run_dir(spec: str) -> None:
    """If ``spec`` names a training run directory, check its ``run.json`` before anything
    loads: a JSON object with a ``config`` entry (ValueError naming the file otherwise; the
    weights and statistics are checked when :func:`load_policy` loads them). A ``spec`` that
    is no run directory passes."""
    import json

    from formation_rl.runs import RUN_JSON

    run = Path(spec)
    if spec in POLICIES or not run.is_dir() or not (run / RUN_JSON).exists():
        return
    path = run / RUN_JSON
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is empty or not valid JSON ({exc}); re-run train.py") from exc
    if not isinstance(data, dict) or not isinstance(data.get("config"), dict):
        raise ValueError(f"{path} is not a train.py run description (no 'config' entry)")


def check_output_dir(path: Path, arg: str = "--out") -> None:
    """``path`` (given as ``arg``) must be a writable directory or creatable as one (no file
    on its way, its nearest existing folder writable)."""
    from formation_rl.runs import check_writable

    check_writable(Path(path), arg)


def check_render_path(path: Path) -> None:
    """``--render`` must name a .gif or .mp4 file (.mp4 needs imageio-ffmpeg)."""
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"--render must name a .gif or .mp4 file, got {str(path)!r}")
    if path.is_dir():
        raise ValueError(f"--render {str(path)!r} is a directory; name a .gif or .mp4 file")
    check_output_dir(path.parent, "--render")
    if suffix == ".mp4":
        try:
            importlib.import_module("imageio_ffmpeg")
        except ImportError as exc:
            raise ValueError(
                "writing .mp4 needs imageio-ffmpeg: pip install imageio-ffmpeg; or render to a .gif"
            ) from exc


def episode_frames(env, policy, seed: int, max_frames: int = MAX_FRAMES) -> tuple[list, float]:
    """At most about ``max_frames`` evenly spaced RGB frames of one episode of ``policy`` on a
    ``render_mode="rgb_array"`` PettingZoo ``env`` (closed afterwards), and the simulated
    seconds between two frames."""
    stride = max(1, math.ceil(env.unwrapped.config.max_steps / max_frames))
    obs, _ = env.reset(seed=seed)
    frames, k = [env.render()], 0
    while env.agents:
        obs, *_ = env.step(policy(obs))
        k += 1
        if k % stride == 0 or not env.agents:
            frames.append(env.render())
    env.close()
    return frames, stride * env.unwrapped.config.dt


def render_episode(
    path: Path,
    task: str,
    preset: str | None,
    *,
    seed: int,
    policy: str,
    conditions: str | None = None,
    env_kwargs: dict[str, Any] | None = None,
    allow_pickle: bool = False,
) -> int:
    """Write one episode as an animated GIF (or MP4 with imageio-ffmpeg); returns frame count."""
    import imageio.v3 as iio

    path = Path(path)
    check_render_path(path)
    env = make_env(task, preset, conditions, render_mode="rgb_array", **dict(env_kwargs or {}))
    frames, frame_seconds = episode_frames(env, load_policy(policy, env, allow_pickle), seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    frame_ms = 1000.0 * frame_seconds
    if path.suffix.lower() == ".gif":
        iio.imwrite(path, np.stack(frames), duration=max(frame_ms, 20.0), loop=0)
    else:
        iio.imwrite(path, np.stack(frames), fps=1000.0 / frame_ms)
    return len(frames)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m baselines.evaluate",
        description="Run a policy for K seeded episodes per task/condition; print mean ± std.",
    )
    p.add_argument(
        "--task",
        nargs="+",
        default=["all"],
        help=f"task names ({', '.join(TASKS)}) or 'all' (default)",
    )
    p.add_argument(
        "--preset",
        default="random",
        help="'random' (default: random starts), 'paper', or another task preset",
    )
    p.add_argument("--episodes", type=int, default=10, help="episodes per task/condition")
    p.add_argument("--seed", type=int, default=0, help="episode k uses reset(seed=SEED + k)")
    p.add_argument(
        "--policy",
        default="baseline",
        help=f"one of {sorted(POLICIES)}, or a run directory written by train.py",
    )
    p.add_argument(
        "--conditions",
        nargs="+",
        default=None,
        help="benchmark condition names passed as conditions= (default: none given)",
    )
    p.add_argument("--dt", type=float, default=None, help="control period (default: env's)")
    p.add_argument(
        "--collisions",
        choices=COLLISION_RULES,
        default=None,
        help="which pairs closer than the collision radius end an episode (default: the env's, "
        "'constrained'; 'any' with --policy barrier)",
    )
    p.add_argument(
        "--neighbours",
        default=None,
        help="nearest-agent slots per observation, a number or 'all' (default 0; 'all' with "
        "--policy barrier)",
    )
    p.add_argument("--max-steps", type=int, default=None, help="episode length in steps")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="directory for evaluation.md, evaluation.csv and episodes.csv",
    )
    p.add_argument(
        "--render",
        type=Path,
        default=None,
        help="write one episode (first task/condition, seed SEED) as .gif/.mp4",
    )
    p.add_argument(
        "--unsafe-pickle",
        action="store_true",
        help="load a run directory's SB3-pickled model.zip/vecnormalize.pkl (older runs); a "
        "pickle can run any code: only for files you trust",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def _neighbours(value: str | None) -> int | str | None:
    """``--neighbours``: an integer, ``"all"`` or None (the env checks the range)."""
    if value is None or value == "all":
        return value
    try:
        return int(value)
    except ValueError:
        return value  # make_config names it


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point (``formation-evaluate``)."""
    parser = _parser()
    args = parser.parse_args(argv)
    tasks = list(TASKS) if args.task == ["all"] else list(args.task)
    preset = None if args.preset == "random" else args.preset
    given = (
        ("dt", args.dt),
        ("max_steps", args.max_steps),
        ("collisions", args.collisions),
        ("neighbours", _neighbours(args.neighbours)),
    )
    env_kwargs = {k: v for k, v in given if v is not None}
    if args.policy == "barrier":  # the barrier senses every agent; any collision counts
        env_kwargs = {"collisions": "any", "neighbours": "all", **env_kwargs}
    conditions: list[str | None] = args.conditions or [None]
    groups = [(t, c) for t in tasks for c in conditions]

    try:  # every input is checked before any episode runs (argparse's exit status 2)
        unknown = [t for t in tasks if t not in TASKS]
        if unknown:
            raise ValueError(f"unknown task(s) {unknown}; choose from {sorted(TASKS)} or all")
        try:
            check_episodes(args.episodes)
        except ValueError as exc:
            raise ValueError(f"--episodes must be a positive integer, got {args.episodes}") from exc
        check_seed(args.seed, "--seed", optional=False)
        last = args.seed + args.episodes - 1
        check_seed(last, "--seed + --episodes - 1 (the last episode's seed)", optional=False)
        if args.out is not None:
            check_output_dir(args.out)
        if args.render is not None:
            check_render_path(args.render)
        check_run_dir(args.policy)
        steps = []  # progress total: max_steps per episode chunk of each group
        for t, c in groups:
            env = make_env(t, preset, c, **env_kwargs)
            steps.append(env.unwrapped.config.max_steps * math.ceil(args.episodes / BATCH))
            load_policy(args.policy, env, args.unsafe_pickle)  # fits every group's env
    except ValueError as exc:
        parser.error(str(exc))
    try:
        return _run(args, argv, tasks, preset, conditions, env_kwargs, steps)
    except OSError as exc:  # e.g. a full disk while writing the results
        where = f"{exc.filename}: " if exc.filename else ""
        parser.exit(2, f"error: {where}{exc.strerror or exc}\n")


def _run(args, argv, tasks, preset, conditions, env_kwargs, steps) -> int:
    """The checked run of :func:`main`: every group's episodes, the table, the files."""
    from tqdm import tqdm

    groups = [(t, c) for t in tasks for c in conditions]
    rows, csv_rows, episode_rows = [], [], []
    with tqdm(total=sum(steps), unit="step", file=sys.stderr, disable=args.no_progress) as bar:
        for t, c in groups:
            bar.set_description(f"{t}/{c or 'default'}")
            ms = evaluate(
                t,
                preset,
                episodes=args.episodes,
                seed=args.seed,
                policy=args.policy,
                conditions=c,
                env_kwargs=env_kwargs,
                progress=bar,
                allow_pickle=args.unsafe_pickle,
            )
            ident = {
                "task": t,
                "preset": args.preset,
                "conditions": c or "default",
                "policy": args.policy,
            }
            summary = summarise(ms)
            rows.append({**ident, **summary_cells(summary)})
            csv_rows.append({**ident, **summary})
            episode_rows += [
                {**ident, "seed": args.seed + k, **metrics_row(m)} for k, m in enumerate(ms)
            ]
    table = markdown_table(rows)
    print(table, end="")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        command = "python -m baselines.evaluate " + " ".join(sys.argv[1:] if argv is None else argv)
        (args.out / "evaluation.md").write_text(f"Generated by `{command}`\n\n{table}")
        write_csv(args.out / "evaluation.csv", csv_rows)
        write_csv(args.out / "episodes.csv", episode_rows)
    if args.render is not None:
        n = render_episode(
            args.render,
            tasks[0],
            preset,
            seed=args.seed,
            policy=args.policy,
            conditions=conditions[0],
            env_kwargs=env_kwargs,
            allow_pickle=args.unsafe_pickle,
        )
        print(f"wrote {args.render} ({n} frames)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

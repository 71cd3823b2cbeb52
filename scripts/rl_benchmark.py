#!/usr/bin/env python
"""Residual, passive and pure RL vs the paper's baseline; writes docs/rl_benchmark.md.

Usage (from the repository root)::

    python scripts/rl_benchmark.py                  # the full benchmark (issue 15): long
    python scripts/rl_benchmark.py --tasks distance bearing --conditions hard \\
        --seeds 0 1 2 --timesteps 1000000
    python scripts/rl_benchmark.py --report-only    # the page from the finished runs only
    python scripts/rl_benchmark.py --reuse          # no training: every run must be finished
    python scripts/rl_benchmark.py --export-models models   # also ship the final policies
    python scripts/rl_benchmark.py --force-stats    # the baseline force statistics behind σ_res
    python scripts/rl_benchmark.py --ray auto --runs /shared/runs   # on a Ray cluster

For every task × condition, each mode (same algorithm, budget and hyperparameters) is trained
for every seed with ``train.py``'s trainer (a run that was killed is resumed from its
checkpoint, a finished one is reused), then the baseline and every finished run are evaluated
on the same seeded episodes (``reset(seed=EVAL_SEED + j)``, ``baselines.evaluate``); the
per-episode results go to ``docs/data/rl_benchmark/<task>-<conditions>.csv`` (next to the
page, committed with it: the page's data, and what a shipped policy must reproduce) and the page
(:mod:`formation_rl.report`: goals, intervals, aggregates, curves, training cost, missing
runs) is computed from them. ``--report-only`` trains nothing; if a run is not finished it
refuses (the page and its data would be rebuilt without it) unless ``--allow-missing`` is
given, which lists unfinished runs as missing, so partial results can be committed as they
come. A hand-written analysis between the markers ``<!-- analysis:start -->`` /
``<!-- analysis:end -->`` in an existing page is kept.

With ``--ray ADDRESS`` every run is a Ray task instead (``formation_rl.cluster``; ``local``
starts Ray here): the runs train in parallel over the cluster's nodes into ``--runs`` (a
filesystem shared by all nodes), a run whose node dies resumes elsewhere from its checkpoint,
and the page is written when all are done (docs/cluster.md).
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from baselines.evaluate import BATCH, evaluate, make_env
from baselines.metrics import episode_metrics, markdown_table, summarise, summary_cells
from baselines.passivity import PassivityController
from baselines.rollout import rollout
from formation_envs.tasks import TASKS
from formation_rl import cli, report, trainer
from formation_rl.action_maps import MODES, default_scales
from formation_rl.algorithms import ALGOS
from formation_rl.config import EVAL_SEED, TrainConfig
from formation_rl.evaluation import env_fingerprint
from formation_rl.runs import check_writable, export_run, is_run_dir, latest_checkpoint, read_run

#: The full benchmark of issue 15: all five tasks × {nominal, hard} × three modes × 3 seeds.
DEFAULT_TASKS = list(TASKS)
DEFAULT_CONDITIONS = ["nominal", "hard"]
DEFAULT_SEEDS = [0, 1, 2]
DEFAULT_MODES = ["residual", "passive", "pure"]
#: Agent-steps per run (the issue: ≥ 10M); ``--timesteps`` overrides it.
BENCHMARK_TIMESTEPS = 10_000_000
#: Evaluation episodes per policy, the same seeds EVAL_SEED + j for all (setup_text: why).
BENCHMARK_EPISODES = 32
#: The training reward of every run: the formation's shared reward (β = 0), and copies that
#: start together (--no-stagger, 8 copies, one episode per copy and rollout). The 90 runs of
#: docs/rl_benchmark.md were trained so before train.py's defaults became per-agent shares and
#: 32 staggered copies (formation_rl.config); keeping them keeps the runs reusable.
BENCHMARK_LOCAL_REWARD = 0.0
#: The honest training reward ``"cost"`` for every mode, pure included: the pure runs of
#: docs/rl_benchmark.md were trained on it before ``--mode pure`` defaulted to ``"log"``
#: (docs/theory.md §12; scripts/learnability.py trains on that one).
BENCHMARK_REWARD = "cost"

#: The repository root (the page's default home, whatever the working directory).
ROOT = Path(__file__).resolve().parents[1]


# =============================================================================== training
def episodes_csv(doc: Path, task: str, cond: str) -> Path:
    """The per-episode CSV of one (task, condition): the page's data, kept beside it."""
    return doc.parent / "data" / "rl_benchmark" / f"{task}-{cond}.csv"


def run_dir(root: Path, cfg: TrainConfig) -> Path:
    return root / cfg.name


def ensure_trained(cfg: TrainConfig, out: Path, reuse: bool) -> dict[str, Any]:
    """Train ``cfg`` into ``out``, resume it if killed, or reuse it if already finished.

    A run whose configuration or env fingerprint (:func:`env_fingerprint`: the
    baseline's cost on the curve seeds) differs from the current one is retrained; with
    ``reuse`` that is an error instead.
    """
    if (out / "run.json").is_file():
        info = read_run(out)
        same_cfg = TrainConfig.from_dict(info["config"]) == cfg
        saved = info.get("baseline_curve") or [np.nan, np.nan]
        same_env = bool(np.allclose(saved, env_fingerprint(cfg), rtol=1e-9))
        if info["status"] == "done" and same_cfg and same_env:
            return info
        if reuse:
            why = (
                "its configuration differs"
                if not same_cfg
                else (
                    "the env changed since it was trained" if not same_env else "it is unfinished"
                )
            )
            raise ValueError(f"--reuse but {out} cannot be reused: {why}")
        if same_cfg and same_env and latest_checkpoint(out) is not None:
            return trainer.run(cfg, out, resume=True, progress=False, evaluate=False)
        if not same_env:
            print(f"{out}: the env changed since it was trained; retraining", file=sys.stderr)
    elif reuse:
        raise ValueError(f"--reuse but {out} has no run; train it first")
    return trainer.run(cfg, out, overwrite=True, progress=False, evaluate=False)


def train_args(args: argparse.Namespace) -> list[str]:
    """The ``train.py`` flags every run of the sweep shares."""
    base = ["--algo", args.algo, "--timesteps", str(args.timesteps), "--n-envs", str(args.n_envs)]
    base += ["--local-reward", f"{BENCHMARK_LOCAL_REWARD:g}", "--no-stagger"]
    base += ["--reward", BENCHMARK_REWARD]
    for item in args.hp:
        base += ["--hp", item]
    if args.max_steps is not None:
        base += ["--max-steps", str(args.max_steps)]
    return base


def check_args(args: argparse.Namespace) -> None:
    """Every bad value before any work (ValueError naming it): counts, paths, and each run's
    training configuration (built once per task × conditions × mode, at the smallest seed)."""
    if args.episodes < 1:
        raise ValueError(f"--episodes must be a positive integer, got {args.episodes}")
    for flag, path in (("--runs", args.runs), ("--export-models", args.export_models)):
        if path is not None and path.exists() and not path.is_dir():
            raise ValueError(f"{flag} {path} is a file, not a directory")
    if args.doc.is_dir():
        raise ValueError(f"--doc {args.doc} is a directory, not a file")
    for flag, path in (
        ("--runs", args.runs),
        ("--export-models", args.export_models),
        ("--doc", args.doc.parent),
    ):
        if path is not None:
            check_writable(path, flag)
    base = train_args(args)
    for task, cond, mode in itertools.product(args.tasks, args.conditions, args.modes):
        run_config(base, task, cond, mode, min(args.seeds))


def run_config(base_args: list[str], task: str, cond: str, mode: str, seed: int) -> TrainConfig:
    """The training configuration of one run of the sweep."""
    return cli.config_from_args(
        cli.parse_args(
            [*base_args, "--task", task, "--conditions", cond, "--mode", mode, "--seed", str(seed)]
        )
    )


def train_all(jobs: list[tuple[TrainConfig, Path]], args: argparse.Namespace) -> None:
    """Every run of the sweep via :func:`ensure_trained`: here, one at a time, or as Ray tasks
    with ``--ray`` (formation_rl.cluster; ``--reuse`` only checks the runs, so it stays
    here)."""
    from formation_rl import cluster

    ray = None if args.reuse else args.ray_options
    try:
        cluster.train_runs(jobs, functools.partial(ensure_trained, reuse=args.reuse), ray)
    except cluster.ClusterError as exc:
        raise ValueError(str(exc)) from None


# =============================================================================== probes
class Probe:
    """A hand-made residual on the baseline (diagnostics, not learned):
    u = clip(u^base + clip(−k ξ_i + b, ±σ_res), ±ū), with ξ_i the agent's observed velocity
    error and b a constant force. The correction is clipped to the residual range, so a probe
    is a policy of the residual learner's class (a function of the local observation)."""

    def __init__(self, env, k: float = 0.0, bias: Sequence[float] | None = None) -> None:
        base = env.unwrapped
        self.ctrl = PassivityController(env, saturate=True)
        self.layout = base.layout
        self.bound = base.config.max_force
        self.sigma = default_scales(base.config)[0]
        self.k = k
        self.bias = np.zeros(base.config.dim) if bias is None else np.asarray(bias, float)

    def batch(self, obs: np.ndarray) -> np.ndarray:
        xi = np.asarray(obs)[..., self.layout.velocity_error]
        du = np.clip(-self.k * xi + self.bias, -self.sigma, self.sigma)
        return np.clip(self.ctrl.batch(obs) + du, -self.bound, self.bound)

    def __call__(self, obs: dict) -> dict:
        names = list(obs)
        u = self.batch(np.stack([obs[a] for a in names]))
        return {a: u[i].astype(np.float32) for i, a in enumerate(names)}


#: The "early" window of the cost split in the diagnostics (s).
EARLY = 5.0


def probe_row(
    label: str, task: str, cond: str | None, episodes: int, env_kwargs: dict, **probe: Any
) -> dict[str, str]:
    """One diagnostics row: the probe (k = 0, no bias: the baseline) on the eval seeds."""
    env = make_env(task, None, cond, **dict(env_kwargs))
    seeds = [EVAL_SEED + j for j in range(episodes)]
    traces = rollout(env, Probe(env, **probe), seeds)
    s = summarise([episode_metrics(t) for t in traces])
    cells = summary_cells(s)
    early = [-np.sum(t.rewards[: int(round(EARLY / t.dt))]) for t in traces]
    total = [-np.sum(t.rewards) for t in traces]
    return {
        "policy": label,
        "episode cost": cells["episode cost"],
        f"share of the cost in the first {EARLY:g} s": f"{np.sum(early) / np.sum(total):.0%}",
        "success rate": cells["success rate"],
        "final formation error": cells["final max formation error"],
        "final velocity error": cells["final max velocity error"],
    }


def diagnostics(task: str, cond: str, episodes: int, env_kwargs: dict) -> list[dict[str, str]]:
    """Where the baseline's cost comes from (each condition alone) and what simple hand-made
    residuals inside the residual range achieve under ``cond`` on the same seeds."""
    from formation_envs.conditions import BENCHMARK_CONDITIONS

    rows = []
    for name in BENCHMARK_CONDITIONS:
        label = f"baseline, '{name}'" + (" alone" if name != cond else "")
        rows.append(probe_row(label, task, name, episodes, env_kwargs))
    wind = BENCHMARK_CONDITIONS[cond].wind_vector(2)
    probes = [
        ("baseline − 1·ξ_i (extra velocity damping, local obs)", {"k": 1.0}),
        ("baseline − 3·ξ_i (extra velocity damping, local obs)", {"k": 3.0}),
    ]
    if np.any(wind):
        probes += [
            ("baseline − wind (oracle feed-forward)", {"bias": -wind}),
            ("baseline − wind − 1·ξ_i (oracle + local)", {"bias": -wind, "k": 1.0}),
        ]
    for label, kw in probes:
        rows.append(probe_row(f"{label}, '{cond}'", task, cond, episodes, env_kwargs, **kw))
    return rows


# =============================================================================== evaluation
def evaluate_group(
    task: str, cond: str, runs: dict[str, dict[int, Path | None]], episodes: int, env_kwargs: dict
) -> list[dict[str, Any]]:
    """The baseline and every finished run on the same seeded episodes EVAL_SEED + j
    (``baselines.evaluate``, batched): the rows of the group's per-episode CSV."""
    kw = dict(episodes=episodes, seed=EVAL_SEED, conditions=cond, env_kwargs=dict(env_kwargs))
    rows = report.episode_rows(report.BASELINE, None, EVAL_SEED, evaluate(task, None, **kw))
    for mode, by_seed in runs.items():
        for seed, d in by_seed.items():
            if d is None:
                continue
            trained = read_run(d)["config"]["env_kwargs"]
            if trained != env_kwargs:
                raise ValueError(
                    f"{d} was trained with env options {trained}, "
                    f"the benchmark evaluates with {env_kwargs}"
                )
            metrics = evaluate(task, None, policy=str(d), **kw)
            rows += report.episode_rows(mode, seed, EVAL_SEED, metrics)
    return rows


def is_finished(cfg: TrainConfig, out: Path) -> bool:
    """Whether ``out`` holds a finished run of exactly ``cfg`` trained on the current env
    (its fingerprint, as :func:`ensure_trained` checks): what the page and ``--report-only`` use."""
    if not is_run_dir(out):
        return False
    info = read_run(out)
    if info["status"] != "done" or TrainConfig.from_dict(info["config"]) != cfg:
        return False
    saved = info.get("baseline_curve") or [np.nan, np.nan]
    return bool(np.allclose(saved, env_fingerprint(cfg), rtol=1e-9))


def evaluate_command(args: argparse.Namespace) -> str:
    """How a shipped policy reproduces its row of the page (per-episode costs in
    ``<out>/episodes.csv``, its mean in the table's cost column)."""
    steps = [] if args.max_steps is None else ["--max-steps", str(args.max_steps)]
    return " ".join(
        [
            f"python -m baselines.evaluate --policy {args.export_models or 'models'}/"
            "<task>-<conditions>-<mode>-seed<k>",
            "--task <task> --conditions <conditions>",
            f"--episodes {args.episodes} --seed {EVAL_SEED}",
            *steps,
            "--out eval/<name>",
        ]
    )


def setup_text(args: argparse.Namespace) -> str:
    """The page's budget and protocol paragraph."""
    hp, policy_kw = cli.config_from_args(cli.parse_args(train_args(args))).hyperparameters()
    return f"""**Budget.** Algorithm {args.algo.upper()} (stable-baselines3), parameter sharing (one
policy on each agent's local observation), {args.timesteps:,} agent-steps per run, seeds
{", ".join(map(str, args.seeds))} for each of the modes {", ".join(args.modes)}, {args.n_envs}
formation copies per run. Hyperparameters: `{hp}`, policy `{policy_kw}` (formation_rl.algorithms
defaults and `--hp`); VecNormalize on observations and rewards; every agent trained on the
formation's shared reward, copies starting together (`--local-reward {BENCHMARK_LOCAL_REWARD:g}
--no-stagger`). Action maps
(formation_rl/action_maps.py): residual u = clip(u^base + σ_res·a, ±ū); passive: the same
through per-agent energy tanks (docs/theory.md §8); pure u = ū_act·a.

**Evaluation.** The baseline and every run on the same {args.episodes} episodes, seeds
{EVAL_SEED}…{EVAL_SEED + args.episodes - 1} (random starts), batched (baselines.evaluate);
per-episode costs, terminations and successes are kept in
`data/rl_benchmark/<task>-<conditions>.csv` beside this page, and every statistic below is
computed from those episodes. Why {BENCHMARK_EPISODES} by default: one batch of the evaluator
(baselines.evaluate.BATCH = {BATCH}), so a policy costs one batched pass, and with 3 seeds a
paired comparison rests on {3 * BENCHMARK_EPISODES} (seed, episode) pairs, more than the 20
the issue asks for so that the episode bootstrap is not carried by a handful of starts.
Success: last-quarter errors below the condition's tolerance (baselines.metrics).
"""


def diagnostics_section(tasks, conditions, episodes: int, env_kwargs: dict) -> str:
    """The baseline under each condition alone and hand-made residuals, per task/condition."""
    parts = [
        "The baseline under each benchmark condition alone, and hand-made residuals on the "
        "baseline (not learned; same episodes), to locate the cost and to show what a simple "
        "correction of size ≲ σ_res can achieve.\n"
    ]
    for task in tasks:
        for cond in conditions:
            parts += [
                f"### {task} / {cond}\n",
                markdown_table(diagnostics(task, cond, episodes, env_kwargs)),
            ]
    return "\n".join(parts)


class _ForceRecorder:
    """The baseline, recording |u^base_i| of every call."""

    def __init__(self, env) -> None:
        self.ctrl = PassivityController(env, saturate=True)
        self.norms: list[np.ndarray] = []

    def batch(self, obs: np.ndarray) -> np.ndarray:
        u = self.ctrl.batch(obs)
        self.norms.append(np.linalg.norm(u, axis=-1).ravel())
        return u


def force_stats(episodes: int) -> None:
    """Baseline force magnitudes |u^base_i| along its own episodes (nominal, random starts)."""
    from formation_envs.tasks import TASKS

    for task in TASKS:
        env = make_env(task, None, None)
        rec = _ForceRecorder(env)
        rollout(env, rec, [EVAL_SEED + j for j in range(episodes)])
        n = np.concatenate(rec.norms)
        print(
            f"{task:14s} |u^base_i| [N]: median {np.median(n):.3f}  p90 "
            f"{np.percentile(n, 90):.3f}  p99 {np.percentile(n, 99):.2f}  max {n.max():.1f}"
        )


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python scripts/rl_benchmark.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--tasks", nargs="+", default=DEFAULT_TASKS)
    p.add_argument("--conditions", nargs="+", default=DEFAULT_CONDITIONS)
    p.add_argument("--algo", choices=ALGOS, default="ppo")
    p.add_argument("--modes", nargs="+", choices=MODES, default=DEFAULT_MODES)
    p.add_argument("--seeds", nargs="+", type=int, default=DEFAULT_SEEDS)
    p.add_argument(
        "--timesteps",
        type=int,
        default=BENCHMARK_TIMESTEPS,
        help="agent-steps per run (default: %(default)s)",
    )
    p.add_argument("--n-envs", type=int, default=8)
    p.add_argument(
        "--episodes",
        type=int,
        default=BENCHMARK_EPISODES,
        help="evaluation episodes, the same seeds for every policy (default: %(default)s)",
    )
    p.add_argument("--max-steps", type=int, default=None, help="episode length (env default)")
    p.add_argument("--hp", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument(
        "--runs",
        "--out",
        type=Path,
        default=Path("runs/benchmark"),
        help="the runs directory (with --ray: on a filesystem shared by every node)",
    )
    p.add_argument("--doc", type=Path, default=ROOT / "docs" / "rl_benchmark.md")
    p.add_argument(
        "--no-diagnostics",
        action="store_true",
        help="skip the per-condition baseline costs and the hand-made residuals",
    )
    p.add_argument("--reuse", action="store_true", help="no training: evaluate finished runs")
    p.add_argument(
        "--report-only",
        action="store_true",
        help="no training: the page from the finished runs (every run must be finished, "
        "unless --allow-missing)",
    )
    p.add_argument(
        "--allow-missing",
        action="store_true",
        help="with --report-only: write the page and its data even if runs are unfinished "
        "(they are listed missing; their rows leave the committed data)",
    )
    p.add_argument(
        "--export-models",
        type=Path,
        default=None,
        metavar="DIR",
        help="copy each finished run's model, statistics and run.json to DIR/<name>/",
    )
    p.add_argument(
        "--ray",
        metavar="ADDRESS",
        default=None,
        help="train the runs as Ray tasks on this cluster ('local': start Ray here; 'auto' or "
        "host:port: an existing one; docs/cluster.md); needs formation-envs[cluster]",
    )
    p.add_argument(
        "--ray-cpus", type=float, default=1.0, help="CPUs per run with --ray (default: 1)"
    )
    p.add_argument(
        "--ray-retries",
        type=int,
        default=3,
        help="restarts of a run whose node died, from its checkpoint (default: 3)",
    )
    p.add_argument(
        "--force-stats", action="store_true", help="print the baseline force statistics and exit"
    )
    args = p.parse_args(argv)
    try:
        check_args(args)
    except ValueError as exc:
        p.error(str(exc))
    args.ray_options = None
    if args.ray is not None:
        from formation_envs.errors import FormationError
        from formation_rl.cluster import RayOptions

        try:
            args.ray_options = RayOptions(args.ray, args.ray_cpus, args.ray_retries)
        except FormationError as exc:
            p.error(str(exc))
    return args


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    try:
        return _main(args, argv)
    except (ValueError, OSError) as exc:  # found once work started: no traceback
        cli.fail(exc)


def _main(args: argparse.Namespace, argv: Sequence[str] | None) -> dict[str, Any]:
    """:func:`main` after the arguments are checked."""
    if args.force_stats:
        force_stats(args.episodes)
        return {}
    given = list(sys.argv[1:] if argv is None else argv)
    command = " ".join(
        [
            "python scripts/rl_benchmark.py",
            *[a for a in given if a not in ("--reuse", "--report-only", "--allow-missing")],
        ]
    )
    base_args = train_args(args)
    env_kwargs = {} if args.max_steps is None else {"max_steps": args.max_steps}
    t0 = time.time()
    groups, figures, results = [], {}, {}
    configs = [
        run_config(base_args, task, cond, mode, seed)
        for task in args.tasks
        for cond in args.conditions
        for mode in args.modes
        for seed in args.seeds
    ]
    if not args.report_only:
        train_all([(cfg, run_dir(args.runs, cfg)) for cfg in configs], args)
    elif not args.allow_missing:
        missing = [cfg.name for cfg in configs if not is_finished(cfg, run_dir(args.runs, cfg))]
        if missing:
            raise ValueError(
                f"--report-only: {len(missing)} of {len(configs)} runs are not finished "
                f"in {args.runs} ({', '.join(missing[:5])}{', …' if len(missing) > 5 else ''}); "
                f"the page {args.doc} and its data would be rebuilt without them. Train them, "
                "point --runs at the finished runs, or pass --allow-missing"
            )
    for task in args.tasks:
        for cond in args.conditions:
            runs: dict[str, dict[int, Path | None]] = {}
            for mode in args.modes:
                for seed in args.seeds:
                    cfg = run_config(base_args, task, cond, mode, seed)
                    out = run_dir(args.runs, cfg)
                    runs.setdefault(mode, {})[seed] = out if is_finished(cfg, out) else None
            group = report.Group(task, cond, runs)
            csv_path = episodes_csv(args.doc, task, cond)
            report.write_episodes(
                csv_path, evaluate_group(task, cond, runs, args.episodes, env_kwargs)
            )
            group.episodes = report.read_episodes(csv_path)
            groups.append(group)
            fig = args.doc.parent / "figures" / f"rl_benchmark_{task}_{cond}.png"
            if report.plot_curves(group, fig):
                figures[group.label] = fig.relative_to(args.doc.parent).as_posix()
            if args.export_models is not None:
                for by_seed in runs.values():
                    for d in filter(None, by_seed.values()):
                        export_run(d, args.export_models)
            results[f"{task}/{cond}"] = {
                policy: [float(c) for c in ep.cost.mean(axis=1)]
                for policy, ep in group.episodes.items()
            }
    setup = setup_text(args)
    if not args.no_diagnostics:
        setup += "\n## Diagnostics\n\n" + diagnostics_section(
            args.tasks, args.conditions, args.episodes, env_kwargs
        )
    page = report.render_page(
        command=command,
        setup=setup,
        groups=groups,
        modes=args.modes,
        algo=args.algo,
        figures=figures,
        evaluate_command=evaluate_command(args),
        analysis=report.kept_analysis(args.doc),
    )
    args.doc.parent.mkdir(parents=True, exist_ok=True)
    args.doc.write_text(page)
    args.runs.mkdir(parents=True, exist_ok=True)
    (args.runs / "results.json").write_text(
        json.dumps(
            {
                "command": command,
                "mean_cost_per_seed": results,
                "wall_seconds": time.time() - t0,
                "load_average": os.getloadavg(),
            },
            indent=2,
        )
    )
    print(f"wrote {args.doc}", file=sys.stderr)
    return results


if __name__ == "__main__":
    main()

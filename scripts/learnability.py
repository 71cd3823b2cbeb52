#!/usr/bin/env python
"""Can standard MARL learners learn the pure force from scratch? Writes docs/learnability.md.

Usage (from the repository root)::

    python scripts/learnability.py                       # the full table: long compute
    python scripts/learnability.py --learners sb3-ppo --tasks displacement distance \\
        --conditions nominal --seeds 0 --timesteps 2500000     # a pilot
    python scripts/learnability.py --report-only         # the page from the saved results
    python scripts/learnability.py --learners mappo --benchmarl-python VENV/bin/python

Learners, each trained on the pure force (no baseline) with the bounded training reward
``reward="log"`` (docs/theory.md §12) and ±1 actions:

* ``sb3-ppo``: ``train.py --mode pure --algo ppo --reward log`` (stable-baselines3 PPO with
  parameter sharing, ``SharedPolicyVecEnv``, train.py's defaults otherwise), trained into
  ``--runs/sb3-ppo/<run name>`` (a killed run resumes, a finished one is reused);
* ``mappo``: BenchMARL's MAPPO on the shipped task config (``formation_envs/conf/task``), with
  the settings of ``scripts/learnability_mappo.py`` (``SETTINGS``: those of the SB3 runs),
  run by ``--benchmarl-python`` (an interpreter with the ``benchmarl`` extra; BenchMARL pins
  an older torchrl, so it usually lives in a venv of its own) through
  ``scripts/learnability_mappo.py`` into ``--runs/mappo/…``.

Every run is evaluated on the benchmark's episodes, seeds EVAL_SEED … EVAL_SEED + 31, with the
honest episode cost (H^cl + effort + the termination charge; ``baselines.rollout``), beside the
paper baseline on the same episodes. The per-episode results go to
``docs/data/learnability/<task>-<conditions>.csv`` (committed with the page): a run whose rows
are there (same learner, seed and budget) is neither trained nor evaluated again, so the table
can be computed over several sessions and committed as it grows. The page states the goal's
verdict per task: pure RL within GOAL_NOMINAL × the baseline's cost under "nominal" on every
task, and cheaper than it under "hard" on at least GOAL_HARD_TASKS of the five.
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import itertools
import json
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from baselines.evaluate import evaluate
from baselines.metrics import EpisodeMetrics
from formation_envs.tasks import TASKS
from formation_rl.config import EVAL_SEED

ROOT = Path(__file__).resolve().parents[1]
LEARNERS = ("sb3-ppo", "mappo")
DEFAULT_CONDITIONS = ("nominal", "hard")
DEFAULT_SEEDS = (0, 1, 2)
#: Agent-steps per run: the calibration trial's budget (pure PPO on displacement/nominal had
#: reached 0.67–0.75 × the baseline by then), within the 2–3M at which the residual learning
#: curves flatten.
DEFAULT_TIMESTEPS = 2_500_000
#: The benchmark's evaluation episodes (seeds EVAL_SEED …), as in docs/rl_benchmark.md.
EPISODES = 32
#: The goal: mean cost ≤ GOAL_NOMINAL × the baseline's under "nominal" on every task, and
#: below the baseline's under "hard" on at least GOAL_HARD_TASKS tasks.
GOAL_NOMINAL = 1.5
GOAL_HARD_TASKS = 3
COLUMNS = ("learner", "run_seed", "timesteps", "episode_seed", "cost", "terminated", "success")
BASELINE = "baseline"


def _rl_benchmark():
    """scripts/rl_benchmark.py as a module (its run configuration and resumable training)."""
    spec = importlib.util.spec_from_file_location(
        "rl_benchmark", ROOT / "scripts" / "rl_benchmark.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("rl_benchmark", module)
    spec.loader.exec_module(module)
    return module


# ============================================================================= results
def data_file(doc: Path, task: str, cond: str) -> Path:
    return doc.parent / "data" / "learnability" / f"{task}-{cond}.csv"


def read_rows(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if rows and set(rows[0]) != set(COLUMNS):
        raise ValueError(f"{path}: expected the columns {COLUMNS}, got {sorted(rows[0])}")
    return rows


def write_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, COLUMNS, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


def metric_rows(
    learner: str, seed: int | str, timesteps: int | str, metrics: Sequence[Any]
) -> list[dict[str, Any]]:
    """CSV rows of one evaluation (episode j ↔ seed EVAL_SEED + j); ``metrics`` items have
    ``cost``, ``terminated`` and ``success``."""
    return [
        {
            "learner": learner,
            "run_seed": seed,
            "timesteps": timesteps,
            "episode_seed": EVAL_SEED + j,
            "cost": repr(float(m.cost)),
            "terminated": int(m.terminated),
            "success": int(m.success),
        }
        for j, m in enumerate(metrics)
    ]


def has_run(rows: list[dict[str, str]], learner: str, seed: int, timesteps: int) -> bool:
    return any(
        r["learner"] == learner and r["run_seed"] == str(seed) and r["timesteps"] == str(timesteps)
        for r in rows
    )


# ============================================================================= training
def sb3_run(args, task: str, cond: str, seed: int) -> list[EpisodeMetrics] | None:
    """Train (or resume, or reuse) one SB3 PPO run, then evaluate it; None if not finished and
    ``--report-only``."""
    rlb = _rl_benchmark()
    base = ["--algo", "ppo", "--timesteps", str(args.timesteps), "--reward", "log"]
    cfg = rlb.run_config(base, task, cond, "pure", seed)
    out = args.runs / "sb3-ppo" / cfg.name
    if args.report_only:
        if not rlb.is_finished(cfg, out):
            return None
    else:
        rlb.ensure_trained(cfg, out, reuse=False)
    kw = dict(episodes=args.episodes, seed=EVAL_SEED, conditions=cond)
    return evaluate(task, None, policy=str(out), **kw)


def mappo_run(args, task: str, cond: str, seed: int) -> list[dict[str, Any]] | None:
    """Train one BenchMARL MAPPO run in ``--benchmarl-python`` and return its evaluation
    (``result.json`` of the run folder); None if not finished and ``--report-only``."""
    out = args.runs / "mappo" / f"{task}-{cond}-mappo-pure-seed{seed}-{args.timesteps}"
    result = out / "result.json"
    if not result.is_file():
        if args.report_only:
            return None
        out.mkdir(parents=True, exist_ok=True)
        cmd = [
            str(args.benchmarl_python), str(ROOT / "scripts" / "learnability_mappo.py"),
            task, cond, str(seed), str(args.timesteps), str(args.episodes), str(out),
        ]  # fmt: skip
        done = subprocess.run(cmd, cwd=ROOT, env=_repo_env(), check=False)
        if done.returncode != 0 or not result.is_file():
            raise RunFailed(f"MAPPO run {out} failed (exit {done.returncode}): {' '.join(cmd)}")
    return json.loads(result.read_text())["episodes"]


class RunFailed(RuntimeError):
    """A training run that ended without a result (the sweep goes on without it)."""


def _repo_env() -> dict[str, str]:
    """The environment of a BenchMARL subprocess: this repository's packages first."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


class _Row:
    def __init__(self, d: dict[str, Any]) -> None:
        self.cost, self.terminated, self.success = d["cost"], d["terminated"], d["success"]


def update_group(args, task: str, cond: str, failed: list[str]) -> list[dict[str, str]]:
    """The group's rows: the saved ones, plus every planned run not in them yet (a run that
    fails is reported in ``failed`` and left out: the next call tries it again)."""
    path = data_file(args.doc, task, cond)
    rows = read_rows(path)
    if not any(r["learner"] == BASELINE for r in rows):
        base = evaluate(task, None, episodes=args.episodes, seed=EVAL_SEED, conditions=cond)
        rows += metric_rows(BASELINE, "", "", base)
        write_rows(path, rows)
    for learner, seed in itertools.product(args.learners, args.seeds):
        if has_run(rows, learner, seed, args.timesteps):
            continue
        print(f"{learner} {task}/{cond} seed {seed}: {args.timesteps:,} agent-steps", flush=True)
        if learner == "sb3-ppo":
            metrics = sb3_run(args, task, cond, seed)
        else:
            try:
                found = mappo_run(args, task, cond, seed)
            except RunFailed as exc:
                failed.append(str(exc))
                print(f"error: {exc}", file=sys.stderr, flush=True)
                continue
            metrics = None if found is None else [_Row(d) for d in found]
        if metrics is None:
            continue
        rows += metric_rows(learner, seed, args.timesteps, metrics)
        write_rows(path, rows)  # after every run: the compute can stop at any time
    return [{k: str(v) for k, v in r.items()} for r in rows]


# ============================================================================= the page
def summary(rows: list[dict[str, str]], learner: str, timesteps: int) -> dict[str, Any] | None:
    """Mean cost, its ratio Σc/Σb to the baseline on the same episodes (pooled over seeds),
    terminated and success shares, and the seeds found; None without any run."""
    base = {r["episode_seed"]: float(r["cost"]) for r in rows if r["learner"] == BASELINE}
    mine = [r for r in rows if r["learner"] == learner and r["timesteps"] == str(timesteps)]
    if not mine:
        return None
    cost = np.array([float(r["cost"]) for r in mine])
    ref = np.array([base[r["episode_seed"]] for r in mine])
    seeds = sorted({int(r["run_seed"]) for r in mine})
    per_seed = [
        float(
            np.sum([float(r["cost"]) for r in mine if int(r["run_seed"]) == s])
            / np.sum([base[r["episode_seed"]] for r in mine if int(r["run_seed"]) == s])
        )
        for s in seeds
    ]
    return {
        "cost": float(cost.mean()),
        "baseline": float(ref.mean()),
        "ratio": float(cost.sum() / ref.sum()),
        "per_seed": per_seed,
        "terminated": float(np.mean([int(r["terminated"]) for r in mine])),
        "success": float(np.mean([int(r["success"]) for r in mine])),
        "seeds": seeds,
    }


def baseline_summary(rows: list[dict[str, str]]) -> dict[str, float]:
    base = [r for r in rows if r["learner"] == BASELINE]
    return {
        "cost": float(np.mean([float(r["cost"]) for r in base])),
        "terminated": float(np.mean([int(r["terminated"]) for r in base])),
        "success": float(np.mean([int(r["success"]) for r in base])),
    }


def command(args) -> tuple[str, bool]:
    """The command that regenerates the page, and whether it is the full table."""
    parts = ["python scripts/learnability.py"]
    full = (
        tuple(args.tasks) == tuple(TASKS)
        and tuple(args.conditions) == DEFAULT_CONDITIONS
        and tuple(args.seeds) == DEFAULT_SEEDS
        and args.timesteps == DEFAULT_TIMESTEPS
    )
    if tuple(args.learners) != LEARNERS:
        parts += ["--learners", *args.learners]
    if not full:
        parts += ["--tasks", *args.tasks]
        parts += ["--conditions", *args.conditions, "--seeds", *map(str, args.seeds)]
        parts += ["--timesteps", str(args.timesteps)]
    return " ".join(parts), full


def page(args, groups: dict[tuple[str, str], list[dict[str, str]]]) -> str:
    cmd, full = command(args)
    lines = ["# Learnability: pure RL from scratch against the paper baseline", ""]
    if not full:
        lines += [
            "> **Pilot, not the learnability table**: a reduced sweep (the learners, tasks, "
            "conditions, seeds and budget of the command below). The full table is "
            "`python scripts/learnability.py`.",
            "",
        ]
    lines += [
        f"Generated by `{cmd}` (its per-episode results: `data/learnability/`).",
        "",
        f"**Setup.** The pure force u = ū·a, a ∈ [−1, 1] (no baseline), learned from scratch "
        f'with the bounded training reward `reward="log"` (docs/theory.md §12), '
        f"{args.timesteps:,} agent-steps per run, seeds {', '.join(map(str, args.seeds))}. "
        "`sb3-ppo`: `train.py --mode pure --algo ppo --reward log` (stable-baselines3 PPO, "
        "parameter sharing over 32 formation copies, train.py's defaults). `mappo`: "
        "BenchMARL MAPPO on the shipped task config with the SB3 runs' settings "
        "(`SETTINGS` in scripts/learnability_mappo.py; docs/ecosystem.md says why).",
        "",
        f"**Evaluation.** Every run and the paper baseline on the same {args.episodes} "
        f"episodes, seeds {EVAL_SEED}…{EVAL_SEED + args.episodes - 1}, with the honest "
        "episode cost (H^cl + effort + the termination charge, docs/theory.md §9): the numbers "
        "of docs/rl_benchmark.md. Ratio: Σ cost / Σ baseline cost over the seeds' episodes "
        "(per seed in brackets); terminated and success: shares of the episodes.",
        "",
        f'**Goal.** Pure RL within {GOAL_NOMINAL}× the baseline\'s cost under "nominal" on '
        f'every task, and cheaper than it under "hard" on at least {GOAL_HARD_TASKS} of '
        f"{len(TASKS)} tasks.",
        "",
        "| task | conditions | policy | seeds | cost | ratio to baseline | terminated | success |",
        "|---|---|---|---|---|---|---|---|",
    ]
    verdict: dict[str, dict[str, list[str]]] = {learner: {} for learner in args.learners}
    for (task, cond), rows in groups.items():
        b = baseline_summary(rows)
        lines.append(
            f"| {task} | {cond} | paper baseline | – | {b['cost']:.4g} | 1 | "
            f"{b['terminated']:.0%} | {b['success']:.0%} |"
        )
        for learner in args.learners:
            s = summary(rows, learner, args.timesteps)
            if s is None:
                lines.append(f"| {task} | {cond} | {learner} | missing | | | | |")
                continue
            seeds = ", ".join(map(str, s["seeds"]))
            per = ", ".join(f"{x:.2f}" for x in s["per_seed"])
            lines.append(
                f"| {task} | {cond} | {learner} | {seeds} | {s['cost']:.4g} | "
                f"{s['ratio']:.3g}× ({per}) | {s['terminated']:.0%} | {s['success']:.0%} |"
            )
            ok = s["ratio"] <= GOAL_NOMINAL if cond == "nominal" else s["ratio"] < 1.0
            if len(s["seeds"]) == len(args.seeds):
                verdict[learner].setdefault(task, []).append(f"{cond}: {'yes' if ok else 'no'}")
    lines += ["", "## Verdict", ""]
    for learner in args.learners:
        marks = verdict[learner]
        nominal = [t for t in args.tasks if "nominal: yes" in marks.get(t, [])]
        hard = [t for t in args.tasks if "hard: yes" in marks.get(t, [])]
        rated = [len(marks.get(t, [])) == len(args.conditions) for t in args.tasks]
        complete = all(rated) and set(args.conditions) == set(DEFAULT_CONDITIONS)
        per_task = "; ".join(f"{t} ({', '.join(marks.get(t, ['missing']))})" for t in args.tasks)
        if complete and full:
            met = len(nominal) == len(TASKS) and len(hard) >= GOAL_HARD_TASKS
            head = "goal met" if met else "goal not met"
        else:
            head = "no verdict (its runs are missing)" if full else "no verdict (a pilot)"
        lines.append(
            f"- **{learner}**: {head}. Within {GOAL_NOMINAL}× under nominal: "
            f"{len(nominal)} of {len(args.tasks)} tasks; cheaper under hard: {len(hard)}. "
            f"Per task: {per_task}."
        )
    return "\n".join(lines) + "\n"


# ============================================================================= the CLI
def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--learners", nargs="+", default=list(LEARNERS), choices=LEARNERS)
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    p.add_argument("--conditions", nargs="+", default=list(DEFAULT_CONDITIONS))
    p.add_argument("--seeds", nargs="+", type=int, default=list(DEFAULT_SEEDS))
    p.add_argument("--timesteps", type=int, default=DEFAULT_TIMESTEPS, help="agent-steps per run")
    p.add_argument("--episodes", type=int, default=EPISODES, help="evaluation episodes")
    p.add_argument("--runs", type=Path, default=ROOT / "runs" / "learnability")
    p.add_argument("--doc", type=Path, default=ROOT / "docs" / "learnability.md")
    p.add_argument(
        "--benchmarl-python",
        type=Path,
        default=Path(sys.executable),
        help="the Python that has BenchMARL (mappo runs; default: this one)",
    )
    p.add_argument("--report-only", action="store_true", help="train nothing: the saved results")
    return p.parse_args(argv)


def check_args(args: argparse.Namespace) -> None:
    from formation_envs.conditions import BENCHMARK_CONDITIONS

    for cond in args.conditions:
        if cond not in BENCHMARK_CONDITIONS:
            raise ValueError(
                f"--conditions: unknown conditions {cond!r}; choose from "
                f"{sorted(BENCHMARK_CONDITIONS)}"
            )
    for flag, v in (("--timesteps", args.timesteps), ("--episodes", args.episodes)):
        if v < 1:
            raise ValueError(f"{flag} must be a positive integer, got {v}")
    if any(s < 0 for s in args.seeds):
        raise ValueError(f"--seeds must be non-negative, got {args.seeds}")
    if "mappo" in args.learners and not args.report_only:
        probe = [str(args.benchmarl_python), "-c", "import benchmarl"]
        try:
            done = subprocess.run(probe, capture_output=True, env=_repo_env(), check=False)
            ok = done.returncode == 0
        except OSError:
            ok = False
        if not ok:
            raise ValueError(
                f"--learners mappo: {args.benchmarl_python} cannot import benchmarl; pass "
                "--benchmarl-python with an interpreter that has the benchmarl extra, or drop "
                "mappo"
            )


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    failed: list[str] = []
    try:
        check_args(args)
        groups = {
            (t, c): update_group(args, t, c, failed)
            for t, c in itertools.product(args.tasks, args.conditions)
        }
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    args.doc.write_text(page(args, groups))
    print(f"wrote {args.doc}")
    if failed:
        print(f"error: {len(failed)} run(s) failed and are missing from the page", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Finished train.py runs against both references: the paper's law and the tuned-gain law.

    python scripts/learned_vs_tuned.py RUN [RUN ...] [--episodes 32] [--seed 1000000]

Every run and both baselines (``baselines.evaluate`` policies ``baseline`` and ``tuned``) play
the same ``--episodes`` episodes of the run's task and conditions, seeds ``--seed`` … (the
benchmark's evaluation seeds by default). Printed as Markdown, one table per task × conditions:
the two baselines' mean episode cost and terminations, then per run its base law (``--base``,
``+ zero init`` with ``--zero-init``, then a non-default ``--local-reward`` β and the ``--hp``
overrides), seed, mean episode cost, terminations and its change
Δ = Σ_e c_e / Σ_e b_e − 1 against each baseline on the same episodes, with the 95%
paired-bootstrap interval over episodes (baselines.statistics.relative_change).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from baselines.statistics import relative_change
from formation_rl.config import EVAL_SEED, LOCAL_REWARD, TrainConfig
from formation_rl.evaluation import episode_scores, saved_config

#: Episodes per policy: the benchmark's evaluation batch (docs/rl_benchmark.md).
EPISODES = 32


def change(cost: np.ndarray, ref: np.ndarray) -> str:
    """Δ against ``ref`` with its 95% paired-bootstrap interval over the episodes."""
    ci = relative_change(cost[None], ref[None], reps=2000).interval
    return f"{ci.point:+.1%} [{ci.low:+.1%}, {ci.high:+.1%}]"


def label(cfg: TrainConfig) -> str:
    """The run's configuration in the table: mode, base law, zero init, a local-reward weight
    other than the default and the ``--hp`` overrides."""
    base = f" on {cfg.base}" if cfg.mode != "pure" else ""
    extra = [f"{k}={v}" for k, v in sorted(cfg.hparams.items())]
    if not cfg.centralised and cfg.local_reward != LOCAL_REWARD:
        extra.insert(0, f"β={cfg.local_reward:g}")
    text = f"{cfg.algo} {cfg.mode}{base}{' + zero init' if cfg.zero_init else ''}"
    return f"{text} ({', '.join(extra)})" if extra else text


def report(runs: list[Path], episodes: int, seed: int) -> str:
    """The Markdown report (module docstring)."""
    groups: dict[tuple, list[tuple[Path, TrainConfig]]] = {}
    for run in runs:
        cfg = saved_config(run)
        key = (cfg.task, cfg.conditions, cfg.preset, json.dumps(cfg.env_kwargs, sort_keys=True))
        groups.setdefault(key, []).append((run, cfg))
    lines: list[str] = []
    for group in groups.values():
        cfg = group[0][1]
        paper, paper_term = episode_scores("baseline", cfg, episodes, seed)
        paper_term = int(paper_term.sum())
        tuned, tuned_term = episode_scores("tuned", cfg, episodes, seed)
        tuned_term = int(tuned_term.sum())
        lines += [
            f"### {cfg.task} / {cfg.conditions or 'default'}, {episodes} episodes, seeds "
            f"{seed}…{seed + episodes - 1}",
            "",
            "| policy | seed | mean episode cost | terminations | Δ vs paper baseline "
            "| Δ vs tuned baseline |",
            "|---|---|---|---|---|---|",
            f"| paper baseline | — | {paper.mean():.3f} | {paper_term} | — "
            f"| {change(paper, tuned)} |",
            f"| tuned baseline | — | {tuned.mean():.3f} | {tuned_term} "
            f"| {change(tuned, paper)} | — |",
        ]
        for run, c in sorted(group, key=lambda rc: (label(rc[1]), rc[1].seed)):
            cost, ended = episode_scores(str(run), c, episodes, seed)
            term = int(ended.sum())
            lines.append(
                f"| {label(c)} | {c.seed} | {cost.mean():.3f} | {term} "
                f"| {change(cost, paper)} | {change(cost, tuned)} |"
            )
        lines.append("")
    return "\n".join(lines).rstrip("\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python scripts/learned_vs_tuned.py", description=__doc__)
    p.add_argument("runs", nargs="+", type=Path, help="finished train.py run directories")
    p.add_argument("--episodes", type=int, default=EPISODES, help="episodes per policy")
    p.add_argument("--seed", type=int, default=EVAL_SEED, help="seed of the first episode")
    args = p.parse_args(argv)
    try:
        if args.episodes < 1:
            raise ValueError(f"--episodes must be a positive integer, got {args.episodes}")
        print(report(args.runs, args.episodes, args.seed))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

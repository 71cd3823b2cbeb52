"""Compare two groups of finished train.py runs on the same seeded episodes.

    python scripts/compare_runs.py --reference RUN [RUN ...] --candidate RUN [RUN ...]

Every run (and the baseline) plays the same ``--episodes`` episodes, seeds ``--seed`` … (the
final comparison's seeds by default), through the batched evaluator. Printed: per run its
interquartile-mean (IQM) and mean episode cost, terminations, and its change against the
baseline (Δ = Σ_e c_e / Σ_e b_e − 1); per group the IQM over runs of Δ against the baseline with
its 95% paired-bootstrap interval (baselines.statistics.relative_change), the candidate
group's change against the reference group on the same episodes, and (equal group sizes: run k
of one against run k of the other, e.g. the same seed) the IQM of the per-episode cost ratios,
which one collision's rest-of-horizon charge cannot dominate. All runs must share the task,
conditions, preset and env arguments. Used by docs/training_speed.md to decide defaults.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from baselines.statistics import iqm, relative_change
from formation_rl.config import EVAL_SEED, TrainConfig
from formation_rl.evaluation import episode_scores, saved_config

#: Episodes per policy: one batch of the evaluator, as in docs/rl_benchmark.md.
EPISODES = 32


def _env_key(cfg: TrainConfig) -> str:
    return json.dumps([cfg.task, cfg.conditions, cfg.preset, cfg.env_kwargs], sort_keys=True)


def compare(reference: list[Path], candidate: list[Path], episodes: int, seed: int) -> str:
    """The Markdown report (module docstring)."""
    runs = [*reference, *candidate]
    cfgs = [saved_config(r) for r in runs]
    keys = {_env_key(c) for c in cfgs}
    if len(keys) > 1:
        raise ValueError(f"the runs do not share one env (task, conditions, preset, args): {keys}")
    cfg = cfgs[0]
    base, base_term = episode_scores("baseline", cfg, episodes, seed)
    costs, terms = {}, {}
    for run in runs:
        costs[run], terms[run] = episode_scores(str(run), cfg, episodes, seed)
    cond = cfg.conditions or "default"
    lines = [
        f"{cfg.task} / {cond}, {episodes} episodes, seeds {seed}…{seed + episodes - 1}",
        "",
        "| run | IQM episode cost | mean episode cost | terminations | Δ vs baseline |",
        "|---|---|---|---|---|",
        f"| baseline | {iqm(base):.3f} | {base.mean():.3f} | {int(base_term.sum())} | — |",
    ]
    for run in runs:
        c = costs[run]
        delta = c.sum() / base.sum() - 1
        lines.append(
            f"| {run} | {iqm(c):.3f} | {c.mean():.3f} | {int(terms[run].sum())} | {delta:+.1%} |"
        )
    lines.append("")
    ref = np.stack([costs[r] for r in reference])
    cand = np.stack([costs[r] for r in candidate])
    for name, group in (("reference", ref), ("candidate", cand)):
        ci = relative_change(group, base[None]).interval
        lines.append(f"- {name} vs baseline: IQM Δ {ci.point:+.1%} [{ci.low:+.1%}, {ci.high:+.1%}]")
    ci = relative_change(cand, ref).interval
    lines.append(
        f"- candidate vs reference (same episodes): IQM Δ {ci.point:+.1%} "
        f"[{ci.low:+.1%}, {ci.high:+.1%}]"
    )
    if len(reference) == len(candidate):  # pairs: reference k with candidate k (e.g. one seed)
        ratio = cand / ref - 1.0
        lines.append(
            f"- candidate vs reference, run k against run k episode by episode (robust to a "
            f"rare collision's charge): IQM of c/c_ref − 1 {iqm(ratio):+.1%}, cheaper on "
            f"{int((ratio < 0).sum())} of {ratio.size}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python scripts/compare_runs.py", description=__doc__)
    p.add_argument("--reference", nargs="+", type=Path, required=True, help="run directories")
    p.add_argument("--candidate", nargs="+", type=Path, required=True, help="run directories")
    p.add_argument("--episodes", type=int, default=EPISODES, help="episodes per policy")
    p.add_argument("--seed", type=int, default=EVAL_SEED, help="seed of the first episode")
    args = p.parse_args(argv)
    try:
        if args.episodes < 1:
            raise ValueError(f"--episodes must be a positive integer, got {args.episodes}")
        print(compare(args.reference, args.candidate, args.episodes, args.seed))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

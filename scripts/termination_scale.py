#!/usr/bin/env python
"""How large a collision looks to the learner: the rest-of-horizon charge after VecNormalize.

An episode terminated at step τ is charged the rest of its horizon in its last reward,
r_τ = −dt (c_τ + (T − τ) M_τ) (docs/theory.md §9). The learner does not see r_τ: SB3's
``VecNormalize`` divides every reward by its running return scale σ_R = √(Var R + ε) and clips
the result to ±``clip_reward`` (10 by default). For every shipped model this replays the
benchmark's evaluation episodes (the same seeds as docs/rl_benchmark.md), and for each
terminated one prints the terminal reward in units of σ_R, |r_τ| / σ_R, beside the clip, and
the share of the terminated episodes' summed |reward| that survives the clipping.

Usage (from the repository root)::

    python scripts/termination_scale.py                       # every shipped model
    python scripts/termination_scale.py --models models/angle-*-residual-seed*
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
from pathlib import Path

import numpy as np

from baselines.evaluate import BATCH, load_policy, make_env
from baselines.rollout import rollout
from formation_rl.config import EVAL_SEED, TrainConfig

ROOT = Path(__file__).resolve().parents[1]
#: The benchmark's evaluation episodes, seeds EVAL_SEED … (scripts/rl_benchmark.py).
EPISODES = 32


def scale_row(model: Path, episodes: int) -> dict | None:
    """The terminal rewards of ``model``'s terminated evaluation episodes, in units of σ_R."""
    cfg = TrainConfig.from_dict(json.loads((model / "run.json").read_text())["config"])
    env = make_env(cfg.task, cfg.preset, cfg.conditions, **cfg.env_kwargs)
    policy = load_policy(str(model), env)
    vecnorm = policy.vecnorm  # the run's statistics (training=False)
    sigma = float(np.sqrt(vecnorm.ret_rms.var + vecnorm.epsilon))
    clip = float(vecnorm.clip_reward)
    traces = rollout(env, policy, range(EVAL_SEED, EVAL_SEED + episodes), max_batch=BATCH)
    env.close()
    ends = [t for t in traces if t.terminated]
    if not ends:
        return None
    terminal = np.array([abs(t.rewards[-1]) / sigma for t in ends])
    # what the learner is given: VecNormalize's own normalisation (scaled by σ_R, clipped)
    seen = sum(np.abs(vecnorm.normalize_reward(np.asarray(t.rewards))).sum() for t in ends)
    honest = sum(np.abs(np.asarray(t.rewards)).sum() / sigma for t in ends)
    return {
        "model": model.name,
        "sigma": sigma,
        "clip": clip,
        "terminated": len(ends),
        "terminal": terminal,
        "kept": seen / honest,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=[str(ROOT / "models" / "*")])
    p.add_argument("--episodes", type=int, default=EPISODES)
    args = p.parse_args(argv)
    models = sorted({Path(m) for pattern in args.models for m in glob.glob(pattern)})
    models = [
        m for m in models if (m / "run.json").is_file() and (m / "vecnormalize.json").is_file()
    ]
    if not models:
        print(
            f"error: no model directory (run.json + vecnormalize.json) in {args.models}",
            file=sys.stderr,
        )
        return 2
    if args.episodes < 1:
        print(f"error: --episodes must be at least 1, got {args.episodes}", file=sys.stderr)
        return 2
    print(
        "| model | σ_R | clip | terminated | terminal \\|r_τ\\|/σ_R: min, median, max "
        "| share of the terminated episodes' \\|reward\\| the learner sees |"
    )
    print("|---|---|---|---|---|---|")
    for model in models:
        row = scale_row(model, args.episodes)
        if row is None:
            continue
        lo, mid, hi = np.min(row["terminal"]), np.median(row["terminal"]), np.max(row["terminal"])
        print(
            f"| {row['model']} | {row['sigma']:.3g} | {row['clip']:g} | {row['terminated']} of "
            f"{args.episodes} | {lo:.3g}, {mid:.3g}, {hi:.3g} | {row['kept']:.0%} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

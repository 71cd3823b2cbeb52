#!/usr/bin/env python
"""The paper baseline with and without the collision barrier (docs/theory.md §11), per task and
condition bundle: writes the section of docs/conditions.md between its barrier markers.

Usage (from the repository root)::

    python scripts/barrier_table.py            # regenerate the section
    python scripts/barrier_table.py --print    # print it instead

Both controllers play the same episodes of the same env: ``collisions="any"`` (two agents
closer than the collision radius end the episode, whether or not they share a constraint) and
``neighbours="all"`` (the barrier's sensing; the paper's law ignores those slots). Episodes:
the benchmark's 32 starts (seeds EVAL_SEED …, docs/rl_benchmark.md) per task and bundle, and
RANDOM_STARTS further random starts per task under "nominal". The cost of the barrier is
measured where the baseline does not collide (a collision's rest-of-horizon charge would
otherwise flatter the barrier): Σ cost with / Σ cost without − 1 over those episodes, and the
worst single one.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from baselines.metrics import episode_metrics
from baselines.passivity import PassivityController
from baselines.rollout import rollout
from formation_envs.conditions import BENCHMARK_CONDITIONS
from formation_envs.config import make_config
from formation_envs.tasks import TASKS

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "conditions.md"
START, END = "<!-- barrier:start -->", "<!-- barrier:end -->"
#: The benchmark's evaluation episodes (formation_rl.config.EVAL_SEED …).
EVAL_SEED, EPISODES = 1_000_000, 32
#: Further random starts per task under "nominal", from this seed on.
RANDOM_SEED, RANDOM_STARTS = 2_000_000, 1000
#: The goals (issue: collision-free by construction): collisions per bundle and the cost.
GOAL_HARD_COLLISIONS = 1
GOAL_COST = 0.05


def episodes(task: str, conditions: str, seeds: range) -> dict[str, tuple[np.ndarray, ...]]:
    """{"paper", "barrier"} → (episode costs, terminated) on the same episodes."""
    cfg = make_config(task, conditions=conditions, collisions="any", neighbours="all")
    out = {}
    for name, barrier in (("paper", False), ("barrier", True)):
        ctrl = PassivityController.from_config(cfg, barrier=barrier)
        ms = [episode_metrics(t) for t in rollout(cfg, ctrl, seeds)]
        out[name] = (np.array([m.cost for m in ms]), np.array([m.terminated for m in ms]))
    return out


def row(task: str, conditions: str, res: dict, n: int) -> tuple[str, dict]:
    (c0, t0), (c1, t1) = res["paper"], res["barrier"]
    safe = ~t0
    change = c1[safe].sum() / c0[safe].sum() - 1 if safe.any() else float("nan")
    worst = float(np.max(c1[safe] / c0[safe]) - 1) if safe.any() else float("nan")
    cells = (
        f"| {task} | {conditions} | {n} | {t0.sum()} | **{t1.sum()}** | {c0.mean():.4g} | "
        f"{c1.mean():.4g} | {change:+.1%} | {worst:+.1%} |"
    )
    return cells, {
        "collisions": int(t1.sum()),
        "change": change,
        "worst": worst,
        "with": float(c1[safe].sum()),
        "without": float(c0[safe].sum()),
    }


def section(progress: bool = True) -> str:
    groups = [
        (t, c, range(EVAL_SEED, EVAL_SEED + EPISODES)) for t in TASKS for c in BENCHMARK_CONDITIONS
    ]
    groups += [(t, "nominal", range(RANDOM_SEED, RANDOM_SEED + RANDOM_STARTS)) for t in TASKS]
    rows, stats = [], {}
    for task, cond, seeds in tqdm(groups, desc="barrier table", disable=not progress):
        cells, s = row(task, cond, episodes(task, cond, seeds), len(seeds))
        rows.append(cells)
        stats[task, cond, len(seeds)] = s
    head = (
        "| task | conditions | episodes | collisions without | collisions with | cost without | "
        "cost with | Δ cost where the baseline does not collide | worst episode |\n"
        "|---|---|---|---|---|---|---|---|---|"
    )
    nominal = [s for (t, c, n), s in stats.items() if c == "nominal"]
    hard = [s for (t, c, n), s in stats.items() if c == "hard"]
    over = [
        f"{t}/{c} ({s['change']:+.1%})"
        for (t, c, n), s in stats.items()
        if c in ("nominal", "hard") and n == EPISODES and s["change"] > GOAL_COST
    ]
    pooled = {
        c: sum(s["with"] for (t, cc, n), s in stats.items() if cc == c and n == EPISODES)
        / sum(s["without"] for (t, cc, n), s in stats.items() if cc == c and n == EPISODES)
        - 1
        for c in ("nominal", "hard")
    }
    lines = [
        f'- 0 collisions under "nominal" on every task, on the {EPISODES} benchmark starts and '
        f"{RANDOM_STARTS} random starts each: "
        + ("**met**." if all(s["collisions"] == 0 for s in nominal) else "**not met**."),
        f'- at most {GOAL_HARD_COLLISIONS} in {EPISODES} under "hard" on every task: '
        + (
            "**met**."
            if all(s["collisions"] <= GOAL_HARD_COLLISIONS for s in hard)
            else "**not met**."
        ),
        f"- at most {GOAL_COST:.0%} dearer, in total over the benchmark episodes where the "
        'baseline does not collide, under "nominal" and "hard": '
        + ("**met** on every task." if not over else f"**not met** on {', '.join(over)}."),
        "- the same pooled over the five tasks' episodes: "
        + ", ".join(f"{c} {v:+.1%}" for c, v in pooled.items())
        + (" (**met**)." if max(pooled.values()) <= GOAL_COST else " (**not met**)."),
    ]
    return "\n".join(
        [
            START,
            "Generated by `python scripts/barrier_table.py`.",
            "",
            head,
            *rows,
            "",
            "Goals:",
            "",
            *lines,
            END,
        ]
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--print", action="store_true", help="print the section, write nothing")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    text = section(progress=not args.no_progress)
    if args.print:
        print(text)
        return 0
    doc = DOC.read_text()
    if START not in doc or END not in doc:
        print(f"error: {DOC} has no {START} … {END} block", file=sys.stderr)
        return 2
    pattern = re.compile(re.escape(START) + ".*?" + re.escape(END), re.S)
    DOC.write_text(pattern.sub(lambda _: text, doc))
    print(f"wrote {DOC.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

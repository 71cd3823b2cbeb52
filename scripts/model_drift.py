#!/usr/bin/env python
"""How closely the shipped models reproduce their benchmark rows on this machine.

Every shipped model (``models/<task>-<conditions>-<mode>-seed<k>/``) is evaluated through
``baselines.evaluate`` on the benchmark's episodes, and its episode costs C_e are compared with
the committed row C°_e of ``docs/data/rl_benchmark/<task>-<conditions>.csv``: the largest and
the median relative difference |C_e / C°_e − 1|, the relative difference of the mean cost, and
whether every episode's termination and success are the same. On the machine that ran the
benchmark all differences are 0; on another CPU torch's float32 rounding differs (README,
"Shipped policies").

Usage (from the repository root)::

    python scripts/model_drift.py                                  # every shipped model
    python scripts/model_drift.py --models 'models/*-seed0'
"""

from __future__ import annotations

import argparse
import glob
import sys
from pathlib import Path

import numpy as np

from formation_rl import report
from formation_rl.runs import RUN_JSON

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "docs" / "data" / "rl_benchmark"
HEADER = (
    "| model | max rel. cost difference | median | mean cost | terminations equal "
    "| successes equal |\n|---|---|---|---|---|---|"
)


def drift(model: Path) -> dict:
    """``model``'s episodes against its committed row (module docstring); ValueError if the
    page's data has no row for it or its episode seeds are not consecutive (the evaluator
    plays seeds s_0, s_0 + 1, …)."""
    row, k, metrics = report.replay_row(model, DATA)
    cost = np.array([m.cost for m in metrics])
    rel = np.abs(cost / row.cost[k] - 1.0)
    return {
        "model": model.name,
        "max": float(rel.max()),
        "median": float(np.median(rel)),
        "mean": float(abs(cost.mean() / row.cost[k].mean() - 1.0)),
        "terminated": [m.terminated for m in metrics] == row.terminated[k].tolist(),
        "success": [m.success for m in metrics] == row.success[k].tolist(),
    }


def format_row(d: dict) -> str:
    yes = {True: "yes", False: "**no**"}
    return (
        f"| {d['model']} | {d['max']:.2e} | {d['median']:.1e} | {d['mean']:.1e} "
        f"| {yes[d['terminated']]} | {yes[d['success']]} |"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--models", nargs="+", default=[str(ROOT / "models" / "*")], help="model dirs or globs"
    )
    args = parser.parse_args(argv)
    dirs = sorted(
        {Path(p) for pat in args.models for p in glob.glob(pat) if (Path(p) / RUN_JSON).is_file()}
    )
    if not dirs:
        parser.error(f"no model directories (with {RUN_JSON}) match {args.models}")
    print(HEADER, flush=True)
    for model in dirs:
        try:
            print(format_row(drift(model)), flush=True)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

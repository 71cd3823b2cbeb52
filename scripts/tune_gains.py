#!/usr/bin/env python
"""Tune the paper's law per task × condition and write docs/references.md.

Usage (from the repository root)::

    python scripts/tune_gains.py            # the search: writes baselines/data/tuned_gains.json
    python scripts/tune_gains.py --tasks distance --conditions hard    # one pair (merged in)
    python scripts/tune_gains.py --report   # docs/references.md from the stored gains

The search is :func:`baselines.tuned.tune` (its module docstring: the training seeds, the grid,
scipy's Nelder–Mead in log-gains). ``--report`` evaluates, on the benchmark's evaluation
episodes (seeds ``EVAL_SEED`` + j, j < 32, the accounting of ``baselines.evaluate``), the paper
gains, the tuned gains and the optimal references of :mod:`baselines.optimal`, and writes the
table with the share of the gap to the optimum each closes.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from baselines import tuned  # noqa: E402
from formation_envs.tasks import TASKS  # noqa: E402

CONDITIONS = ["nominal", "hard"]
REPORT = ROOT / "docs" / "references.md"


def cpu_name() -> str:
    """The CPU model (``/proc/cpuinfo`` on Linux), else ``platform.processor()``."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def search(tasks: list[str], conditions: list[str], path: Path) -> None:
    """Tune every pair and merge the results into ``path``."""
    import scipy

    data = json.loads(path.read_text()) if path.exists() else {"gains": {}, "results": {}}
    for task in tasks:
        for cond in conditions:
            t0 = time.time()
            res = tuned.tune(task, cond)
            data["gains"].setdefault(task, {})[cond] = res.pop("gains")
            data["results"].setdefault(task, {})[cond] = res
            print(
                f"{task}/{cond}: {data['gains'][task][cond]} train cost {res['train_cost']:.4g} "
                f"(paper {res['paper_train_cost']:.4g}), {res['evaluations']} evaluations, "
                f"{time.time() - t0:.0f} s",
                flush=True,
            )
            data["search"] = {
                "command": "python scripts/tune_gains.py",
                "seeds": [tuned.TUNE_SEED, tuned.TUNE_SEED + tuned.TUNE_EPISODES - 1],
                "grid": tuned.GRID,
                "bounds": [tuned.LOW, tuned.HIGH],
                "optimiser": f"scipy {scipy.__version__} Nelder-Mead in log-gains, "
                f"at most {tuned.MAX_EVALUATIONS} evaluations after the grid",
                "cpu": cpu_name(),
                "date": time.strftime("%Y-%m-%d", time.gmtime()),
            }
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python scripts/tune_gains.py", description=__doc__)
    p.add_argument("--tasks", nargs="+", default=list(TASKS), help="tasks (default: all)")
    p.add_argument("--conditions", nargs="+", default=CONDITIONS, help="default: nominal hard")
    p.add_argument("--report", action="store_true", help="write docs/references.md instead")
    p.add_argument("--gains-file", type=Path, default=tuned.TUNED_GAINS_FILE)
    p.add_argument("--out", type=Path, default=REPORT, help="the report page (with --report)")
    args = p.parse_args(argv)
    from formation_envs.conditions import BENCHMARK_CONDITIONS

    unknown = [t for t in args.tasks if t not in TASKS]
    unknown += [c for c in args.conditions if c not in BENCHMARK_CONDITIONS]
    if unknown:
        p.error(f"unknown task or conditions {unknown}")
    if args.report:
        from baselines.optimal import report_page  # noqa: PLC0415

        args.out.write_text(report_page(args.tasks, args.conditions, args.gains_file))
        print(f"wrote {args.out}")
    else:
        search(args.tasks, args.conditions, args.gains_file)
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    raise SystemExit(main())

#!/usr/bin/env python
"""Hyperparameter search with Ray Tune (ASHA) over formation_rl's trainer; writes docs/cluster.md.

Usage (from the repository root; needs ``pip install formation-envs[cluster]``)::

    python scripts/tune_search.py --ray local                   # the search in docs/cluster.md
    python scripts/tune_search.py --ray auto --trials 64 --timesteps 2000000   # on a cluster

Every trial is one training run (``formation_rl.trainer.run``, residual PPO by default) with a
sampled learning rate, residual scale σ_res, rollout length ``n_steps`` and minibatch size
(:data:`SPACE`), reserving ``--cpus`` CPUs. Each learning-curve point (the deterministic policy's
mean episode cost on the fixed curve seeds, every ``timesteps / points`` agent-steps) is reported
to Tune through the trainer's ``on_curve_point`` hook; ASHA stops the trials that are behind at
each rung. The best trial that reached the full budget is then evaluated against the baseline
on the evaluation seeds, and the results (trials table, best configuration, its comparison)
replace the block between ``<!-- tune:start -->`` and ``<!-- tune:end -->`` of ``--doc``.
Run directories go to ``--out``/runs/<trial id> (a shared filesystem on a real cluster, as for
scripts/rl_benchmark.py --ray), Tune's own records to ``--out``/tune.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from formation_rl.config import CURVE_EPISODES, TrainConfig

START, END = "<!-- tune:start -->", "<!-- tune:end -->"
METRIC = "cost"  # the mean episode cost −Σr on the curve seeds (lower is better)


def search_space() -> dict[str, Any]:
    """The sampled hyperparameters (Ray Tune distributions)."""
    from ray import tune

    return {
        "learning_rate": tune.loguniform(1e-4, 1e-3),
        "residual_scale": tune.uniform(0.25, 1.5),
        "n_steps": tune.choice([100, 200, 400]),
        "batch_size": tune.choice([320, 800, 1600]),
    }


#: Human-readable form of :func:`search_space` (docs).
SPACE = (
    "learning rate log-uniform in [1e-4, 1e-3]; residual scale σ_res uniform in [0.25, 1.5] N; "
    "rollout length n_steps ∈ {100, 200, 400} steps per sub-env; minibatch size ∈ "
    "{320, 800, 1600} agent-steps"
)


def trial_config(base: TrainConfig, sample: dict[str, Any]) -> TrainConfig:
    """``base`` with a sampled point of the search space."""
    hp = {
        **base.hparams,
        "learning_rate": float(sample["learning_rate"]),
        "n_steps": int(sample["n_steps"]),
        "batch_size": int(sample["batch_size"]),
    }
    return replace(base, residual_scale=float(sample["residual_scale"]), hparams=hp)


def make_trainable(base: TrainConfig, runs_root: Path):
    """The Tune function trainable: one training run, reporting every curve point."""

    def trainable(sample: dict[str, Any]) -> None:
        from ray import tune

        from formation_rl import trainer

        cfg = trial_config(base, sample)
        out = runs_root / tune.get_context().get_trial_id()

        def report(steps: int, costs) -> None:
            tune.report({METRIC: float(costs.mean()), "agent_steps": int(steps)})

        trainer.run(cfg, out, overwrite=True, progress=False, evaluate=False, on_curve_point=report)

    return trainable


def run_search(args: argparse.Namespace) -> dict[str, Any]:
    """The ASHA search (module docstring); returns what :func:`write_doc` needs."""
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler
    from ray.tune.search import BasicVariantGenerator

    from formation_rl import cluster
    from formation_rl.evaluation import env_fingerprint

    base = base_config(args)
    out = args.out.resolve()
    cluster.connect(args.ray)
    scheduler = ASHAScheduler(
        time_attr="training_iteration",
        max_t=args.points,
        grace_period=1,
        reduction_factor=2,
    )
    tuner = tune.Tuner(
        tune.with_resources(make_trainable(base, out / "runs"), {"cpu": args.cpus}),
        param_space=search_space(),
        tune_config=tune.TuneConfig(
            metric=METRIC,
            mode="min",
            scheduler=scheduler,
            num_samples=args.trials,
            search_alg=BasicVariantGenerator(random_state=args.search_seed),
        ),
        run_config=tune.RunConfig(storage_path=str(out / "tune"), name="search", verbose=1),
    )
    t0 = time.time()
    grid = tuner.fit()
    wall = time.time() - t0
    trials = []
    for r in grid:
        if r.metrics_dataframe is None or r.metrics_dataframe.empty:
            continue
        df = r.metrics_dataframe
        trials.append(
            {
                "trial": r.metrics["trial_id"],
                "config": {
                    k: r.config[k]
                    for k in ("learning_rate", "residual_scale", "n_steps", "batch_size")
                },
                "points": int(df["training_iteration"].max()),
                "agent_steps": int(df["agent_steps"].max()),
                "cost": float(df[METRIC].iloc[-1]),
                "curve": [float(c) for c in df[METRIC]],
            }
        )
    finished = [t for t in trials if t["points"] >= args.points]
    if not finished:
        raise SystemExit("error: no trial reached the full budget; raise --trials or --timesteps")
    best = min(finished, key=lambda t: t["cost"])
    best_cfg = trial_config(base, best["config"])
    from formation_rl.evaluation import compare

    rows, _, _ = compare(out / "runs" / best["trial"], best_cfg, best_cfg.eval_episodes)
    result = {
        "command": args.command,
        "wall_seconds": wall,
        "baseline_curve_cost": float(env_fingerprint(base)[0]),
        "base_config": asdict(base),
        "trials": trials,
        "best": best,
        "best_comparison": rows,
        "cpus_per_trial": args.cpus,
        "cluster_resources": _resources(),
    }
    (out / "search.json").write_text(json.dumps(result, indent=2, default=float))
    return result


def _resources() -> dict[str, float]:
    import ray

    return {k: v for k, v in ray.cluster_resources().items() if k in ("CPU", "GPU")}


def base_config(args: argparse.Namespace) -> TrainConfig:
    """The fixed part of every trial (task, budget, seed, curve points)."""
    return TrainConfig(
        task=args.task,
        conditions=args.conditions,
        algo="ppo",
        mode="residual",
        timesteps=args.timesteps,
        seed=args.seed,
        n_envs=args.n_envs,
        checkpoint_every=math.ceil(args.timesteps / args.points),
    )


# =============================================================================== doc
def doc_block(res: dict[str, Any]) -> str:
    """The generated part of docs/cluster.md."""
    from baselines.metrics import fmt, markdown_table

    base = res["baseline_curve_cost"]
    b = res["base_config"]
    rows, best_id = [], res["best"]["trial"]
    for t in sorted(res["trials"], key=lambda t: (-t["points"], t["cost"])):
        c = t["config"]
        rows.append(
            {
                "trial": t["trial"] + (" **(best)**" if t["trial"] == best_id else ""),
                "learning rate": f"{c['learning_rate']:.2e}",
                "σ_res [N]": f"{c['residual_scale']:.2f}",
                "n_steps": str(c["n_steps"]),
                "batch size": str(c["batch_size"]),
                "curve points": str(t["points"]),
                "agent-steps": f"{t['agent_steps']:,}",
                "cost at each point": ", ".join(fmt(x) for x in t["curve"]),
                "last cost vs baseline": f"{(t['cost'] - base) / base:+.1%}",
            }
        )
    best = res["best"]["config"]
    best_cmd = (
        f"python train.py --task {b['task']} --conditions {b['conditions']} --mode residual "
        f"--local-reward {b.get('local_reward', 0.0):g} --timesteps {b['timesteps']} "
        f"--seed {b['seed']} --n-envs {b['n_envs']} "
        f"{'--stagger' if b.get('stagger', False) else '--no-stagger'} "
        f"--checkpoint-every {b['checkpoint_every']} "
        f"--residual-scale {best['residual_scale']!r} "
        f"--hp learning_rate={best['learning_rate']!r} --hp n_steps={best['n_steps']} "
        f"--hp batch_size={best['batch_size']}"
    )
    best_txt = (
        f"learning rate {best['learning_rate']:.3g}, σ_res {best['residual_scale']:.3g} N, "
        f"n_steps {best['n_steps']}, batch size {best['batch_size']}"
    )
    cpus = res["cluster_resources"].get("CPU", 0)
    return f"""
Generated by `{res["command"]}`: {len(res["trials"])} trials in
{res["wall_seconds"] / 60:.1f} min wall-clock on a Ray instance with {cpus:g} CPUs,
{res["cpus_per_trial"]:g} per trial. Task {b["task"]} / {b["conditions"]}, residual PPO,
at most {b["timesteps"]:,} agent-steps per trial, seed {b["seed"]}, {b["n_envs"]} formation
copies. Search space: {SPACE}. ASHA (grace period 1 curve point, reduction factor 2) on the
mean episode cost of the deterministic policy on the {CURVE_EPISODES} fixed curve seeds,
reported at every curve point (every {b["checkpoint_every"]:,} agent-steps); the baseline's
cost on the same seeds is {fmt(base)}.

| | |
|---|---|
| best configuration (lowest last cost among trials that reached the full budget) | {best_txt} |
| train it alone | `{best_cmd}` |

{markdown_table(rows)}

The best trial's final policy against the baseline on the evaluation seeds (random starts,
the same episodes for both):

{markdown_table(res["best_comparison"])}
"""


def write_doc(path: Path, block: str) -> None:
    """Replace the generated block of ``path`` (which must hold the two markers)."""
    text = path.read_text() if path.is_file() else ""
    if START not in text or END not in text:
        raise SystemExit(f"error: --doc {path} has no {START} … {END} block to replace")
    head, tail = text[: text.index(START) + len(START)], text[text.index(END) :]
    path.write_text(f"{head}\n{block}\n{tail}")


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python scripts/tune_search.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--ray",
        default="local",
        metavar="ADDRESS",
        help="'local' (default: start Ray here), 'auto' or host:port",
    )
    p.add_argument("--task", default="distance")
    p.add_argument("--conditions", default="hard")
    p.add_argument("--trials", type=int, default=10, help="sampled configurations")
    p.add_argument("--timesteps", type=int, default=300_000, help="agent-steps per trial (max)")
    p.add_argument("--points", type=int, default=4, help="curve points (Tune reports) per trial")
    p.add_argument("--n-envs", type=int, default=8)
    p.add_argument("--seed", type=int, default=0, help="training seed of every trial")
    p.add_argument("--search-seed", type=int, default=0, help="seed of the sampled configs")
    p.add_argument("--cpus", type=float, default=1.0, help="CPUs per trial")
    p.add_argument("--out", type=Path, default=Path("runs/tune"))
    p.add_argument("--doc", type=Path, default=Path("docs/cluster.md"))
    p.add_argument(
        "--doc-only",
        action="store_true",
        help="no search: rewrite the doc's block from --out/search.json",
    )
    args = p.parse_args(argv)
    for name in ("trials", "points"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be ≥ 1, got {getattr(args, name)}")
    if not args.cpus > 0:
        p.error(f"--cpus must be > 0, got {args.cpus}")
    try:
        base_config(args)
    except ValueError as exc:
        p.error(str(exc))
    given = list(sys.argv[1:] if argv is None else argv)
    args.command = " ".join(["python scripts/tune_search.py", *given])
    return args


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    if args.doc_only:
        path = args.out / "search.json"
        if not path.is_file():
            raise SystemExit(f"error: --doc-only: {path} does not exist; run the search first")
        res = json.loads(path.read_text())
    else:
        res = run_search(args)
    write_doc(args.doc, doc_block(res))
    print(f"best: {res['best']['config']} (cost {res['best']['cost']:.4g}); wrote {args.doc}")
    return res


if __name__ == "__main__":
    main()

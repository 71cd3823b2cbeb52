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
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from baselines import tuned
from formation_envs.tasks import TASKS
from formation_rl.config import EVAL_SEED

ROOT = Path(__file__).resolve().parents[1]

CONDITIONS = ["nominal", "hard"]
#: The benchmark's evaluation episodes (scripts/rl_benchmark.py's BENCHMARK_EPISODES).
EPISODES = 32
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


# ==================================================================================== report
def _evaluate(task: str, cond: str, policy) -> tuple[np.ndarray, int]:
    """Episode costs on the benchmark's evaluation seeds and the number of terminations."""
    from baselines.evaluate import make_env
    from baselines.metrics import episode_metrics
    from baselines.rollout import rollout

    env = make_env(task, None, cond)
    traces = rollout(env, policy(env), [EVAL_SEED + j for j in range(EPISODES)])
    return np.array([episode_metrics(t).cost for t in traces]), sum(t.terminated for t in traces)


def exact_check(cond: str = "nominal") -> dict[str, float]:
    """The exact LQR on displacement: its plans from the evaluation starts, their KKT
    residuals, how many inputs sit at the bound, and the played-back episode costs against
    the plans' costs (float32 actions, as the env takes them)."""
    from baselines.evaluate import make_env
    from baselines.metrics import episode_metrics
    from baselines.optimal import ExactLQR, kkt_residual, riccati_plan, solve_box_qp
    from baselines.rollout import rollout
    from formation_envs.engine import Engine

    env = make_env("displacement", None, cond)
    cfg, seeds = env.unwrapped.config, [EVAL_SEED + j for j in range(EPISODES)]
    played = [episode_metrics(t).cost for t in rollout(env, ExactLQR(env), seeds)]
    engine = Engine(cfg, len(seeds))
    for c, s in enumerate(seeds):
        engine.seed(s, c)
    engine.reset()
    lqr, bound, T = ExactLQR(env), float(cfg.max_force), cfg.max_steps
    out = {"kkt": 0.0, "rel_diff_played": 0.0, "rel_diff_optimum": 0.0, "iterations": 0}
    at_bound, leaves = [], 0
    for c, cost in enumerate(played):
        x0 = lqr.initial_state(engine.sim.q[c], engine.sim.qdot[c], 0.0)
        U, it = solve_box_qp(lqr.model, x0, T, -bound, bound)
        leaves += bool(np.max(np.abs(riccati_plan(lqr.model, x0, T))) > bound)
        at_bound.append(int(np.sum(np.abs(U) >= bound)))
        plan32 = lqr.model.cost(x0, U.astype(np.float32).astype(float))
        out["kkt"] = max(out["kkt"], kkt_residual(lqr.model, x0, U, -bound, bound))
        out["rel_diff_played"] = max(out["rel_diff_played"], abs(cost - plan32) / cost)
        out["rel_diff_optimum"] = max(
            out["rel_diff_optimum"], abs(cost - lqr.model.cost(x0, U)) / cost
        )
        out["iterations"] = max(out["iterations"], it)
    out |= {"leaves": leaves, "at_bound_max": max(at_bound), "at_bound_total": sum(at_bound)}
    out["bound"] = bound
    return out


def _cell(costs: np.ndarray, terminated: int) -> str:
    return f"{costs.mean():.4g} ± {costs.std():.3g} ({terminated})"


def report_page(tasks: list[str], conditions: list[str], path: Path) -> str:
    """docs/references.md: paper vs tuned gains vs the optimal references."""
    from baselines.optimal import ExactLQR, LinearisedLQR, check_exact
    from baselines.passivity import Gains, PassivityController
    from baselines.stability import max_stable_dt
    from formation_envs.config import make_config

    stored = tuned.stored_results(path)
    search_info = stored["search"]
    rows, gains_rows = [], []
    for task in tasks:
        for cond in conditions:
            gains = tuned.tuned_gains(task, cond, path)
            paper = _evaluate(task, cond, lambda env: PassivityController(env, saturate=True))
            tuned_ = _evaluate(task, cond, lambda env, g=gains: PassivityController(env, g))
            try:
                check_exact(make_config(task, conditions=cond))
                ref, kind = _evaluate(task, cond, ExactLQR), "exact optimum (`lqr`)"
            except ValueError:
                ref, kind = _evaluate(task, cond, LinearisedLQR), "achieved, not a bound (`tvlqr`)"
            gap = paper[0].mean() - ref[0].mean()
            share = f"{(paper[0].mean() - tuned_[0].mean()) / gap:.0%}"
            if ref[0].mean() >= tuned_[0].mean():  # the reference locates no optimum here
                share = "— (reference dearer than tuned)"
            rows.append(
                f"| {task} | {cond} | {_cell(*paper)} | {_cell(*tuned_)} | "
                f"{tuned_[0].mean() / paper[0].mean() - 1:+.0%} | {_cell(*ref)} | {kind} | "
                f"{share} |"
            )
            res = stored["results"][task][cond]
            fields = tuned.searched_fields(task)
            gains_rows.append(
                f"| {task} | {cond} | "
                + ", ".join(f"{f} = {getattr(gains, f):.3g}" for f in fields)
                + f" | {res['paper_train_cost']:.4g} → {res['train_cost']:.4g} | "
                f"{max_stable_dt(make_config(task, conditions=cond), gains):.3g} | "
                f"{res['evaluations']} | {res['cpu_seconds']:.0f} |"
            )
    exact = "displacement" in tasks and "nominal" in conditions
    check = exact_check() if exact else None
    ablation = without_stiffness(path) if exact else None
    lo, hi = search_info["seeds"]
    return _PAGE.format(
        date=time.strftime("%Y-%m-%d", time.gmtime()),
        cpu=cpu_name(),
        eval_lo=EVAL_SEED,
        eval_hi=EVAL_SEED + EPISODES - 1,
        episodes=EPISODES,
        tune_lo=lo,
        tune_hi=hi,
        tune_episodes=hi - lo + 1,
        grid=", ".join(
            f"{k} ∈ {{{', '.join(f'{x:g}' for x in v)}}}" for k, v in tuned.GRID.items()
        ),
        low=tuned.LOW,
        high=tuned.HIGH,
        optimiser=search_info["optimiser"],
        search_cpu=search_info["cpu"],
        search_date=search_info["date"],
        search_seconds=sum(
            r["cpu_seconds"] for t in stored["results"].values() for r in t.values()
        ),
        paper_gains=", ".join(f"{k} = {v:g}" for k, v in vars(Gains()).items()),
        rows="\n".join(rows),
        gains_rows="\n".join(gains_rows),
        check=_check_text(check),
        ablation=_ablation_text(ablation),
        dt=make_config(tasks[0]).dt,
    )


def without_stiffness(path: Path, task: str = "displacement", cond: str = "nominal") -> dict:
    """The same search with k_f held at 1 (only D_t and the dampings), evaluated as the rows
    are: what the stiffness gain adds."""
    from baselines.optimal import ExactLQR
    from baselines.passivity import Gains, PassivityController

    fields = [f for f in tuned.searched_fields(task) if f != "k_f"]
    res = tuned.tune(task, cond, fields=fields)
    gains = Gains(**res["gains"])
    costs = {
        "paper": _evaluate(task, cond, lambda env: PassivityController(env, saturate=True))[0],
        "no_kf": _evaluate(task, cond, lambda env: PassivityController(env, gains))[0],
        "tuned": _evaluate(
            task, cond, lambda env: PassivityController(env, tuned.tuned_gains(task, cond, path))
        )[0],
        "optimum": _evaluate(task, cond, ExactLQR)[0],
    }
    return {"gains": res["gains"], "task": task, "cond": cond} | {
        k: float(v.mean()) for k, v in costs.items()
    }


def _ablation_text(a: dict | None) -> str:
    if a is None:
        return "(displacement/nominal not in this report)"
    gap = a["paper"] - a["optimum"]
    gains = ", ".join(f"{k} = {v:.3g}" for k, v in a["gains"].items())
    return (
        f"The same search on {a['task']}/{a['cond']} with k_f held at 1 (the paper's law, its "
        f"dampings only) finds {gains}: mean cost {a['no_kf']:.4g} on the evaluation episodes, "
        f"{(a['paper'] - a['no_kf']) / gap:.0%} of the gap to the optimum closed, against "
        f"{a['tuned']:.4g} and {(a['paper'] - a['tuned']) / gap:.0%} with k_f searched too "
        f"(paper {a['paper']:.4g}, optimum {a['optimum']:.4g})."
    )


def _check_text(check: dict | None) -> str:
    if check is None:
        return "(displacement/nominal not in this report)"
    return (
        f"On the {EPISODES} evaluation starts the unconstrained optimum (the Riccati plan) "
        f"leaves the action box ±{check['bound']:g} N in {check['leaves']} episodes, so the box "
        f"is active: the constrained optimum holds {check['at_bound_total']} force components "
        f"at the bound in all (at most {check['at_bound_max']} in one episode, all in the first "
        f"steps), found in at most {check['iterations']} active-set iterations, with a KKT "
        f"residual of at most {check['kkt']:.1e} (relative to the cost's gradient at zero "
        f"force). Played back "
        f"in the env (actions rounded to float32, the env's action dtype), each episode's cost "
        f"equals the plan's cost to {check['rel_diff_played']:.1e} (relative; the same float32 "
        f"actions) and the float64 optimum's cost to {check['rel_diff_optimum']:.1e}."
    )


_PAGE = """# Tuned and optimal references

Generated by `python scripts/tune_gains.py --report` on {date} ({cpu}).
Every number below comes from that command; the tuned gains it evaluates are those stored in
`baselines/data/tuned_gains.json` by `python scripts/tune_gains.py` (the search, run on
{search_date}, {search_cpu}, {search_seconds:.0f} s of CPU in all).

How far is the paper's controller from the best achievable cost on the benchmark, and how much
of that distance does tuning its gains close?

## The rows

* **paper**: `PassivityController` with the paper's gains ({paper_gains}), clipped to the
  action space (`python -m baselines.evaluate --policy baseline`).
* **tuned**: the same law with the gains tuned for the task and condition
  (`Gains.tuned(task, conditions)`, `--policy tuned`), including the formation stiffness k_f of
  docs/theory.md §3 (k_f = 1 is the paper's law; any k_f ≥ 0 keeps it passive). Still
  distributed: each agent's force uses only its own observation.
* **reference**: centralised, full-state controllers that read the true state (positions and
  velocities of every agent, undelayed and noise-free) and know the nominal plant
  (`baselines/optimal.py`):
  * on **displacement / nominal**, the **exact optimum** (`--policy lqr`): the plant is linear and
    the cost quadratic, so the minimum of the env's episode cost over all force sequences in the
    action box is a convex QP (finite-horizon LQR with the env's exact zero-order hold and the
    stage cost c_k = H^cl(x_{{k+1}}) + w·|u_k|² exactly as `formation_envs.engine` charges it, the
    box ±max_force handled exactly by an active-set method). No controller can do better on
    these starts.
  * elsewhere, **achieved, not a bound** (`--policy tvlqr`): time-varying LQR gains of the
    linearisation at the target shape, applied to the state relative to the target shape
    re-aligned to the formation at every step (translation, and rotation and scale where the
    constraints allow them; a failed agent is left out), clipped to the action space. A better
    controller may exist; under "hard" it ignores the force limit, the unknown masses and the
    wind in its design.

## Episode costs

The benchmark's {episodes} evaluation episodes, seeds {eval_lo}…{eval_hi} (random starts,
`reset(seed=…)`), costed as `baselines.evaluate` costs them (−Σ_t r_t, a terminated episode
charged the rest of its horizon, docs/theory.md §9): mean ± std over the episodes, and in
parentheses the number of terminated episodes. "tuned vs paper" is the change of the mean cost;
"gap closed" is (paper − tuned) / (paper − reference), the share of the distance from the paper's
controller to the reference that the tuned gains cover. Where the reference costs more than the
tuned gains, it says nothing about the optimum (which is below both) and the share is not
given: there the linearised design is not a good approximation (the constraints are
nonlinear away from the target shape; under "hard" its design also knows no force limit, no
mass mismatch and no collisions).

| task | conditions | paper | tuned | tuned vs paper | reference | reference kind | gap closed |
|---|---|---|---|---|---|---|---|
{rows}

## The exact optimum, checked

{check}

## What the stiffness gain adds

{ablation}

## The search

Per task × condition, `baselines.tuned.tune` minimises the mean episode cost on {tune_episodes}
training episodes, seeds {tune_lo}…{tune_hi} (disjoint from the evaluation seeds above and from
every training run's seeds), over the logarithms of the velocity damping D_t, the formation
damping of each constraint type of the task and the stiffness k_f, each in [{low:g}, {high:g}]:
first a grid ({grid}; every formation damping takes the one grid value), then {optimiser},
started from the grid's best point (or the paper's gains, if better). The stored gains are the
best point evaluated. Training cost: paper gains → tuned gains on the training episodes;
max stable dt: the largest control period at which the tuned law's sampled closed loop is
stable on the nominal plant (`baselines.stability.max_stable_dt`, docs/theory.md §7; the env's
is {dt:g} s).

| task | conditions | tuned gains | training cost | max stable dt [s] | evaluations | CPU s |
|---|---|---|---|---|---|---|
{gains_rows}
"""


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
        args.out.write_text(report_page(args.tasks, args.conditions, args.gains_file))
        print(f"wrote {args.out}")
    else:
        search(args.tasks, args.conditions, args.gains_file)
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    raise SystemExit(main())

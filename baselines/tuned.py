"""The paper's law with tuned gains: a searched :class:`~baselines.passivity.Gains` per task ×
benchmark condition (docs/references.md).

The search (:func:`tune`, run by ``python scripts/tune_gains.py``) minimises the mean episode
cost J(g) = (1/K) Σ_k −Σ_t r_t of the clipped controller on K training episodes, seeds
:data:`TUNE_SEED` … :data:`TUNE_SEED` + K − 1 (disjoint from the benchmark's evaluation seeds
``formation_rl.config.EVAL_SEED`` + j and from every training run's), over x = log g for the
gains of :func:`searched_fields`: the velocity damping D^t, the formation damping of each of the
task's constraint types, and the formation stiffness k_f. It evaluates a coarse grid
(:data:`GRID`), then runs scipy's bounded Nelder–Mead from its best point. Results live in
``baselines/data/tuned_gains.json``; :func:`tuned_gains` (also ``Gains.tuned``) loads them.
"""

from __future__ import annotations

import itertools
import json
import time
import warnings
from dataclasses import replace
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from baselines.passivity import DAMPING_GAIN, Gains, PassivityController

Array = np.ndarray

#: The stored tuned gains (package data).
TUNED_GAINS_FILE = Path(__file__).with_name("data") / "tuned_gains.json"
#: First training seed of the search (episode k: ``reset(seed=TUNE_SEED + k)``).
TUNE_SEED = 2_000_000
#: Training episodes per cost evaluation.
TUNE_EPISODES = 64
#: The coarse grid: D^t, every formation damping (one common value), k_f.
GRID: dict[str, tuple[float, ...]] = {
    "D_t": (1.0, 3.0, 10.0),
    "damping": (0.1, 1.0),
    "k_f": (1.0, 3.0),
}
#: Box of the search, each gain in [LOW, HIGH] (D^t·dt/m ≥ 2 diverges: dt = 0.05, m ≥ 0.5).
LOW, HIGH = 1e-2, 20.0
#: Nelder–Mead: at most this many cost evaluations after the grid; it stops earlier when the
#: simplex is within X_TOL in every log-gain and its costs within F_RTOL of the start's cost.
MAX_EVALUATIONS = 80
X_TOL = 0.02
F_RTOL = 1e-4
#: Nelder–Mead's first simplex: the grid's best point and a step of STEP in each log-gain.
STEP = 0.5


def searched_fields(task: str) -> list[str]:
    """The :class:`Gains` fields searched for ``task``: D_t, its types' dampings, k_f."""
    from formation_envs.config import make_config

    kinds = list(make_config(task).formation.groups)
    return ["D_t", *[DAMPING_GAIN[k] for k in kinds], "k_f"]


def condition_name(config) -> str:
    """The benchmark name of ``config.conditions`` (``formation_envs.conditions``), or
    ValueError when they are not one of the benchmark bundles."""
    from formation_envs.conditions import BENCHMARK_CONDITIONS

    for name, cond in BENCHMARK_CONDITIONS.items():
        if cond == config.conditions:
            return name
    raise ValueError(
        "tuned gains exist for the benchmark conditions only "
        f"({sorted(BENCHMARK_CONDITIONS)}); this env's conditions are none of them"
    )


@cache
def _stored(path: Path = TUNED_GAINS_FILE) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"no tuned gains: {path} is missing; run scripts/tune_gains.py") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path.name} is unreadable ({exc}); run scripts/tune_gains.py") from exc
    if not isinstance(data, dict) or not isinstance(data.get("gains"), dict):
        raise ValueError(f"{path.name} has no 'gains' table; run scripts/tune_gains.py")
    return data


def stored_results(path: Path = TUNED_GAINS_FILE) -> dict[str, Any]:
    """The stored search: ``{"search": {...}, "gains": {task: {conditions: {field: g}}},
    "results": {task: {conditions: {...}}}}`` (a copy)."""
    return json.loads(json.dumps(_stored(path)))


def tuned_gains(task: str, conditions: str, path: Path = TUNED_GAINS_FILE) -> Gains:
    """The tuned :class:`Gains` of ``task`` under the benchmark ``conditions``."""
    table = _stored(path)["gains"]
    if task not in table:
        raise ValueError(f"no tuned gains for task {task!r}; tuned tasks: {sorted(table)}")
    if conditions not in table[task]:
        raise ValueError(
            f"no tuned gains for {task!r} under conditions {conditions!r}; "
            f"tuned conditions: {sorted(table[task])}"
        )
    return Gains(**table[task][conditions])


def tuned_controller(env) -> PassivityController:
    """The clipped :class:`PassivityController` of ``env`` with the gains tuned for its task and
    benchmark conditions (the ``"tuned"`` policy of ``baselines.evaluate``)."""
    config = getattr(env, "unwrapped", env).config
    gains = tuned_gains(config.task.name, condition_name(config))
    return PassivityController(env, gains, saturate=True)


def episode_costs(task: str, conditions: str, gains: Gains, seeds: list[int]) -> Array:
    """Episode costs −Σr of the clipped controller with ``gains`` on ``reset(seed=s)`` episodes
    (``baselines.evaluate``'s env and accounting: :func:`baselines.rollout.rollout`)."""
    from baselines.evaluate import make_env
    from baselines.metrics import episode_metrics
    from baselines.rollout import rollout

    env = make_env(task, None, conditions)
    with warnings.catch_warnings():  # the search visits gains the stability check warns about
        warnings.simplefilter("ignore")
        policy = PassivityController(env, gains, saturate=True)
    traces = rollout(env, policy, seeds)
    return np.array([episode_metrics(t).cost for t in traces])


def _gains_at(x: Array, fields: list[str]) -> Gains:
    return replace(Gains(), **dict(zip(fields, np.exp(x).tolist(), strict=True)))


def tune(
    task: str,
    conditions: str,
    *,
    seeds: list[int] | None = None,
    max_evaluations: int = MAX_EVALUATIONS,
    grid: dict[str, tuple[float, ...]] | None = None,
    fields: list[str] | None = None,
) -> dict[str, Any]:
    """Search the gains of ``task`` under ``conditions`` (module docstring); returns the best
    gains found (``"gains"``), their and the paper gains' mean training cost, and the counts.
    ``grid``: the coarse grid's values per :data:`GRID` key (default :data:`GRID`);
    ``fields``: the gains searched (default :func:`searched_fields`; the others keep the
    paper's values)."""
    from scipy.optimize import minimize

    seeds = list(range(TUNE_SEED, TUNE_SEED + TUNE_EPISODES)) if seeds is None else list(seeds)
    fields = searched_fields(task) if fields is None else list(fields)
    unknown = [f for f in fields if f not in searched_fields(task)]
    if unknown:
        raise ValueError(
            f"cannot search {unknown} for {task!r}: choose from {searched_fields(task)}"
        )
    lo, hi = np.log(LOW), np.log(HIGH)
    seen: dict[tuple[float, ...], float] = {}

    def cost(x: Array) -> float:
        x = np.clip(np.asarray(x, dtype=float), lo, hi)
        key = tuple(np.round(x, 12).tolist())
        if key not in seen:
            seen[key] = float(np.mean(episode_costs(task, conditions, _gains_at(x, fields), seeds)))
        return seen[key]

    start = time.process_time()
    values = GRID if grid is None else grid
    pick = {"D_t": 0, "k_f": 2}  # a grid point's value of each field (dampings: index 1)
    points = [
        np.log([p[pick.get(f, 1)] for f in fields])
        for p in itertools.product(values["D_t"], values["damping"], values["k_f"])
    ]
    points = list({tuple(p): p for p in points}.values())  # a field not searched: fewer points
    paper = np.log([getattr(Gains(), f) for f in fields])
    best = min([paper, *points], key=cost)
    grid_evaluations = len(seen)
    # the first simplex: the best grid point and a step of STEP in each log-gain
    simplex = np.vstack([best, best + STEP * np.eye(len(fields))])
    res = minimize(
        cost,
        best,
        method="Nelder-Mead",
        bounds=[(lo, hi)] * len(fields),
        options={
            "maxfev": max_evaluations,
            "xatol": X_TOL,
            "fatol": F_RTOL * cost(best),
            "initial_simplex": np.clip(simplex, lo, hi),
        },
    )
    x = min(seen, key=seen.get)  # the best point evaluated (Nelder–Mead's, or the grid's)
    gains = _gains_at(np.array(x), fields)
    return {
        "gains": {f: getattr(gains, f) for f in fields},
        "train_cost": seen[x],
        "paper_train_cost": cost(paper),
        "evaluations": len(seen),
        "grid_evaluations": grid_evaluations,
        "nelder_mead_iterations": int(res.nit),
        "cpu_seconds": round(time.process_time() - start, 1),
    }

"""The residual-RL benchmark page: per-episode evaluation files, statistics, goals, figures.

``scripts/rl_benchmark.py`` trains and evaluates; this module turns what it evaluated into the
page ``docs/rl_benchmark.md``. Everything is computed from *episodes*, never from means: every
policy (the baseline and every trained run) is evaluated on the same seeded episodes
``reset(seed=EVAL_SEED + j)``, one CSV per (task, condition) (:func:`write_episodes`) with a row
per (policy, training seed, episode). The statistics are those of :mod:`baselines.statistics`:

* per task and condition, each policy's IQM episode cost over (seed, episode) with its paired
  bootstrap interval, and its relative cost change Δ vs the baseline on the identical episodes
  (ratio of sums, IQM over seeds) with its interval; success and termination rates
  (:mod:`baselines.metrics`: success = last-quarter errors below the condition's tolerance);
* across tasks, rliable's aggregate: IQM over (seed, task) of Δ_r, stratified bootstrap;
* the issue's goals (:func:`baselines.statistics.goal_table`) for ``residual`` and ``passive``;
* passive vs residual: the share ρ = (1 − C_pass/C_base) / (1 − C_res/C_base) of the plain
  residual's cost reduction the energy-tank residual keeps (C: total cost over the shared
  episodes, mean over seeds), with its paired bootstrap interval; the goal is ρ ≥ 80 %;
* learning curves from each run's ``eval_curve.csv`` and the training cost from ``run.json``.

Runs that are not finished yet are listed as missing; every table uses what is there.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from baselines.metrics import EpisodeMetrics, fmt, markdown_table
from baselines.statistics import (
    EvalScores,
    Interval,
    episode_iqm_interval,
    goal_table,
    iqm_interval,
    paired_bootstrap_ci,
    relative_change,
    relative_change_per_run,
    termination_change,
)
from formation_envs.errors import FormationError
from formation_rl.runs import EVAL_CURVE_FILE, read_csv, read_run

BASELINE = "baseline"
#: The passive mode's goal: it keeps at least this share of the plain residual's reduction.
RETENTION_GOAL = 0.80
#: Bootstrap replications of every interval on the page.
REPS = 10_000
#: Columns of the per-episode CSV of one (task, condition).
EPISODE_COLUMNS = ("policy", "run_seed", "episode_seed", "cost", "terminated", "success")
START, END = "<!-- analysis:start -->", "<!-- analysis:end -->"


# ============================================================================ episode files
def episode_rows(
    policy: str, run_seed: int | None, first_seed: int, metrics: Sequence[EpisodeMetrics]
) -> list[dict[str, Any]]:
    """CSV rows of one policy's evaluation: episode j has seed ``first_seed + j``;
    ``run_seed`` is the training seed (None for the baseline)."""
    return [
        {
            "policy": policy,
            "run_seed": "" if run_seed is None else run_seed,
            "episode_seed": first_seed + j,
            "cost": repr(float(m.cost)),
            "terminated": int(m.terminated),
            "success": int(m.success),
        }
        for j, m in enumerate(metrics)
    ]


def write_episodes(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """Write the per-episode CSV of one (task, condition) (costs as exact float reprs)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(EPISODE_COLUMNS))
        w.writeheader()
        w.writerows(rows)


@dataclass(frozen=True)
class PolicyEpisodes:
    """One policy on one (task, condition): arrays (runs, episodes), runs in ``seeds`` order
    (``(None,)`` for the baseline), episodes in seed order ``episode_seeds``."""

    seeds: tuple[int | None, ...]
    episode_seeds: tuple[int, ...]
    cost: np.ndarray
    terminated: np.ndarray
    success: np.ndarray

    @property
    def scores(self) -> EvalScores:
        return EvalScores(self.cost, self.terminated)


def read_episodes(path: Path) -> dict[str, PolicyEpisodes]:
    """The per-episode CSV of one (task, condition) → policy → :class:`PolicyEpisodes`.

    FormationError (a ValueError) naming the file if a column is missing or the policies'
    episodes differ (the statistics need identical evaluation episodes)."""
    with Path(path).open(newline="") as fh:
        reader = csv.DictReader(fh)
        missing = set(EPISODE_COLUMNS) - set(reader.fieldnames or ())
        if missing:
            raise FormationError(f"{path}: missing columns {sorted(missing)}")
        rows = list(reader)
    grouped: dict[str, dict[int | None, list[dict]]] = {}
    for r in rows:
        seed = None if r["run_seed"] == "" else int(r["run_seed"])
        grouped.setdefault(r["policy"], {}).setdefault(seed, []).append(r)
    out: dict[str, PolicyEpisodes] = {}
    reference: tuple[int, ...] | None = None
    for policy, by_seed in grouped.items():
        seeds = tuple(sorted(by_seed, key=lambda s: -1 if s is None else s))
        eps = [sorted(by_seed[s], key=lambda r: int(r["episode_seed"])) for s in seeds]
        ep_seeds = {tuple(int(r["episode_seed"]) for r in e) for e in eps}
        if len(ep_seeds) != 1 or (reference is not None and ep_seeds != {reference}):
            raise FormationError(f"{path}: policies were not evaluated on the same episodes")
        reference = ep_seeds.pop()

        def col(name: str, kind: type, eps: list = eps) -> np.ndarray:
            return np.array([[kind(r[name]) for r in e] for e in eps])

        out[policy] = PolicyEpisodes(
            seeds=seeds,
            episode_seeds=reference,
            cost=col("cost", float),
            terminated=col("terminated", int).astype(bool),
            success=col("success", int).astype(bool),
        )
    return out


def replay_row(model: Path, data: Path) -> tuple[PolicyEpisodes, int, list[EpisodeMetrics]]:
    """Replay a shipped model (``models/<task>-<conditions>-<mode>-seed<k>/``) on the episodes
    of its committed row in ``data/<task>-<conditions>.csv``: (its policy's
    :class:`PolicyEpisodes`, the index k of its seed there, the model's episode metrics in
    episode-seed order). ValueError naming the file if the data or the row is missing, or the
    row's episode seeds are not consecutive (the evaluator plays s_0, s_0 + 1, …)."""
    import json

    from formation_rl.config import TrainConfig
    from formation_rl.evaluation import evaluate_on
    from formation_rl.runs import RUN_JSON

    cfg = TrainConfig.from_dict(json.loads((Path(model) / RUN_JSON).read_text())["config"])
    table = Path(data) / f"{cfg.task}-{cfg.conditions}.csv"
    if not table.is_file():
        raise ValueError(f"{Path(model).name}: the page's data {table} is missing")
    row = read_episodes(table).get(cfg.mode)
    if row is None or cfg.seed not in row.seeds:
        raise ValueError(f"{table} has no row for {Path(model).name}")
    seeds = row.episode_seeds
    if seeds != tuple(range(seeds[0], seeds[0] + len(seeds))):
        raise ValueError(f"{table}: episode seeds {seeds} are not consecutive")
    return row, row.seeds.index(cfg.seed), evaluate_on(str(model), cfg, len(seeds), seeds[0])


# ============================================================================ one group
@dataclass
class Group:
    """One (task, condition): the expected runs per mode (seed → run directory, None when the
    run is not finished) and the evaluated episodes (:func:`read_episodes`)."""

    task: str
    condition: str
    runs: dict[str, dict[int, Path | None]]
    episodes: dict[str, PolicyEpisodes] = field(default_factory=dict)

    @property
    def label(self) -> str:
        return f"{self.task} / {self.condition}"

    def missing(self) -> list[str]:
        """``mode seed k`` of every expected run that is not finished."""
        return [
            f"{mode} seed {s}" for mode, by in self.runs.items() for s, d in by.items() if d is None
        ]


def _pct(x: float) -> str:
    return f"{x:+.1%}"


def _ci(i: Interval, pct: bool = True) -> str:
    f = _pct if pct else fmt
    return f"{f(i.point)} [{f(i.low)}, {f(i.high)}]"


def results_rows(group: Group, algo: str) -> list[dict[str, str]]:
    """Per policy: IQM cost and Δ vs the baseline with 95 % intervals, rates."""
    base = group.episodes[BASELINE]
    rows = []
    for policy, ep in group.episodes.items():
        is_base = policy == BASELINE
        change = term = None
        if not is_base:
            change = relative_change(ep.cost, base.cost, reps=REPS)
            term = termination_change(ep.terminated, base.terminated, reps=REPS)
        rows.append(
            {
                "task": group.task,
                "conditions": group.condition,
                "policy": "baseline (paper, clipped)" if is_base else f"{algo} {policy}",
                "seeds": "—" if is_base else ", ".join(map(str, ep.seeds)),
                "episodes per seed": str(ep.cost.shape[1]),
                "IQM episode cost [95% CI]": _ci(episode_iqm_interval(ep.cost, reps=REPS), False),
                "mean cost per seed": ", ".join(fmt(c) for c in ep.cost.mean(axis=1)),
                "Δ cost vs baseline [95% CI]": "—" if change is None else _ci(change.interval),
                "success rate": f"{ep.success.mean():.0%}",
                "termination rate": f"{ep.terminated.mean():.0%}",
                "Δ termination rate [95% CI]": "—" if term is None else _ci(term.interval),
            }
        )
    return rows


def retention(passive: np.ndarray, residual: np.ndarray, baseline: np.ndarray) -> np.ndarray:
    """ρ = (1 − C_pass/C_base) / (1 − C_res/C_base), C_x = Σ_e mean_r x[r, e]; vectorised over
    leading bootstrap axes (..., R, E). −inf where the residual reduces nothing (0/0)."""

    def total(x: np.ndarray) -> np.ndarray:
        return np.mean(x, axis=-2).sum(axis=-1)

    b = total(baseline)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = (b - total(passive)) / (b - total(residual))
    return np.where(np.isnan(rho), -np.inf, rho)


def retention_interval(group: Group) -> Interval | None:
    """ρ of :func:`retention` with its paired bootstrap interval (None without both modes)."""
    if not {"passive", "residual"} <= set(group.episodes):
        return None
    arrays = [group.episodes[k].cost for k in ("passive", "residual", BASELINE)]
    return paired_bootstrap_ci(arrays, retention, reps=REPS)


def retention_rows(groups: Sequence[Group]) -> list[dict[str, str]]:
    rows = []
    for g in groups:
        rho = retention_interval(g)
        if rho is None:
            continue
        base = g.episodes[BASELINE].cost
        reduction = {
            k: -relative_change_per_run(g.episodes[k].cost, base).mean()
            for k in ("residual", "passive")
        }
        if reduction["residual"] <= 0:
            verdict = "not met: the plain residual reduces nothing to keep"
        elif rho.point >= RETENTION_GOAL:
            verdict = "met" + ("" if rho.low >= RETENTION_GOAL else " (interval reaches below)")
        else:
            verdict = f"not met: ρ = {rho.point:.0%} < {RETENTION_GOAL:.0%}"
        rows.append(
            {
                "task": g.task,
                "conditions": g.condition,
                "cost reduction, residual": f"{reduction['residual']:.1%}",
                "cost reduction, passive": f"{reduction['passive']:.1%}",
                "share kept ρ [95% CI]": f"{rho.point:.0%} [{rho.low:.0%}, {rho.high:.0%}]",
                f"goal ρ ≥ {RETENTION_GOAL:.0%}": verdict,
            }
        )
    return rows


def aggregate_rows(groups: Sequence[Group], modes: Sequence[str]) -> list[dict[str, str]]:
    """rliable's aggregate per condition and mode: IQM over (seed, task) of Δ_r vs the baseline,
    stratified bootstrap over tasks; only tasks with the same number of seeds are pooled."""
    rows = []
    for cond in dict.fromkeys(g.condition for g in groups):
        for mode in modes:
            per_task = {
                g.task: relative_change_per_run(g.episodes[mode].cost, g.episodes[BASELINE].cost)
                for g in groups
                if g.condition == cond and mode in g.episodes
            }
            if not per_task:
                continue
            counts = {len(v) for v in per_task.values()}
            if len(counts) != 1:
                cell = "— (tasks have different numbers of finished seeds)"
            else:
                agg = iqm_interval(np.array(list(per_task.values())).T, reps=REPS)
                cell = _ci(agg)
            rows.append(
                {
                    "conditions": cond,
                    "mode": mode,
                    "tasks": ", ".join(per_task),
                    "seeds per task": ", ".join(str(len(v)) for v in per_task.values()),
                    "IQM Δ cost vs baseline over (seed, task) [95% CI]": cell,
                }
            )
    return rows


def goal_section(groups: Sequence[Group], policy: str) -> str:
    """``goal_table(policy=...)``: the goal rows with their evidence and the verdicts."""
    results: dict[str, dict[str, dict[str, EvalScores]]] = {}
    for g in groups:
        if policy in g.episodes:
            results.setdefault(g.task, {})[g.condition] = {
                k: v.scores for k, v in g.episodes.items()
            }
    if not results:
        return f"_No finished {policy} runs yet._\n"
    try:
        table = goal_table(results, policy=policy, reps=REPS)
    except ValueError as exc:  # neither hard nor nominal evaluated
        return f"_Not evaluated: {exc}._\n"
    return markdown_table(table.markdown_rows()) + "\n" + table.verdict() + "\n"


def training_rows(groups: Sequence[Group]) -> list[dict[str, str]]:
    """One row per finished run: agent-steps, wall time (learning + in-training evaluation),
    agent-steps/s of learning, 1-min load average at the end."""
    rows = []
    for g in groups:
        for mode, by_seed in g.runs.items():
            for seed, d in by_seed.items():
                if d is None:
                    continue
                info = read_run(d)
                wall = info["train_seconds"] + info.get("checkpoint_seconds", 0.0)
                load = info.get("load_average")
                rows.append(
                    {
                        "task": g.task,
                        "conditions": g.condition,
                        "mode": mode,
                        "seed": str(seed),
                        "agent-steps": f"{info['num_timesteps']:,}",
                        "wall time [s]": f"{wall:.0f}",
                        "agent-steps/s": f"{info['steps_per_second']:.0f}",
                        "1-min load average": f"{load[0]:.1f}" if load else "—",
                    }
                )
    return rows


# ============================================================================ figures
def plot_curves(group: Group, path: Path) -> bool:
    """Learning curves of one (task, condition): per mode the deterministic policy's cost on
    the fixed curve seeds (``eval_curve.csv``), mean over seeds with a min–max band, and the
    baseline's level on the same seeds. False (nothing written) without any curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    baseline = None
    for k, (mode, by_seed) in enumerate(group.runs.items()):
        curves = [read_csv(d / EVAL_CURVE_FILE) for d in by_seed.values() if d is not None]
        curves = [c for c in curves if c]
        if not curves:
            continue
        n = min(len(c) for c in curves)
        t = np.array([r["timesteps"] for r in curves[0][:n]])
        m = np.array([[r["cost_mean"] for r in c[:n]] for c in curves])
        baseline = curves[0][0]["baseline_cost_mean"]
        ax.plot(t, m.mean(0), "o-", color=f"C{k}", label=f"{mode} ({len(curves)} seeds)")
        ax.fill_between(t, m.min(0), m.max(0), color=f"C{k}", alpha=0.15)
    if baseline is None:
        plt.close(fig)
        return False
    ax.axhline(baseline, color="k", ls="--", label="baseline (same seeds)")
    ax.set_xlabel("agent-steps")
    ax.set_ylabel("episode cost −Σr (fixed curve episodes)")
    ax.set_yscale("log")
    ax.set_title(f"{group.label}: mean over seeds, band min–max")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


# ============================================================================ the page
SECTIONS = (
    "## Goals: residual",
    "## Goals: passive",
    "## Passive vs residual",
    "## Results per task",
    "## Aggregates across tasks",
    "## Learning curves",
    "## Training cost",
    "## Missing runs",
    "## Shipped policies",
    "## Analysis",
)


def kept_analysis(path: Path) -> str:
    """The hand-written text between the analysis markers of an existing page (or a stub)."""
    if path.is_file():
        text = path.read_text()
        if START in text and END in text:
            kept = text[text.index(START) + len(START) : text.index(END)]
            if kept.strip():
                return kept
    return "\n_(no analysis written yet)_\n"


def render_page(
    *,
    command: str,
    setup: str,
    groups: Sequence[Group],
    modes: Sequence[str],
    algo: str,
    figures: Mapping[str, str],
    evaluate_command: str,
    analysis: str,
) -> str:
    """The Markdown page; ``figures``: group label → relative figure path; ``setup``: the
    budget paragraph; ``evaluate_command``: how a shipped policy reproduces its row."""
    evaluated = [g for g in groups if BASELINE in g.episodes]
    out = [
        "# Residual RL vs pure RL vs the paper's baseline\n",
        f"Regenerate this page (trains only what is missing, reuses finished runs):\n\n"
        f"    {command}\n\n"
        f"From the finished runs only, without training (refused if a run is unfinished; "
        f"add --allow-missing to list those as missing):\n\n"
        f"    {command} --report-only\n",
        setup,
    ]
    for policy in ("residual", "passive"):
        out += [f"{SECTIONS[0 if policy == 'residual' else 1]}\n", goal_section(evaluated, policy)]
    rows = retention_rows(evaluated)
    out += [
        f"{SECTIONS[2]}\n",
        "The passive (energy-tank) residual's guarantee holds by construction: its work is "
        "bounded by the tanks (docs/theory.md §8). ρ is the share of the plain residual's cost "
        "reduction it keeps (total cost over the shared episodes, mean over seeds).\n",
        markdown_table(rows) if rows else "_Needs finished residual and passive runs._\n",
        f"{SECTIONS[3]}\n",
        "IQM over (seed, episode) with a paired bootstrap interval (whole runs and the shared "
        "episodes redrawn); Δ is the ratio-of-sums cost change vs the baseline on identical "
        "episodes, IQM over seeds (baselines/statistics.py).\n",
    ]
    out += [markdown_table(results_rows(g, algo)) for g in evaluated] or ["_Nothing yet._\n"]
    agg = aggregate_rows(evaluated, modes)
    out += [
        f"{SECTIONS[4]}\n",
        "rliable's aggregate: IQM over (seed, task) of Δ_r, stratified bootstrap (tasks as "
        "strata).\n",
        markdown_table(agg) if agg else "_Nothing yet._\n",
        f"{SECTIONS[5]}\n",
    ]
    out += [f"![{label}]({p})\n" for label, p in figures.items()] or ["_No curves yet._\n"]
    train = training_rows(groups)
    missing = [f"- {g.label}: {', '.join(g.missing())}" for g in groups if g.missing()]
    out += [
        f"{SECTIONS[6]}\n",
        markdown_table(train) if train else "_No finished runs yet._\n",
        f"{SECTIONS[7]}\n",
        ("\n".join(missing) + "\n") if missing else "None: every run of the command finished.\n",
        f"{SECTIONS[8]}\n",
        "`models/<task>-<conditions>-<mode>-seed<k>/` (written by `--export-models models`) "
        "holds a run's final model, its VecNormalize statistics and run.json. Its row of "
        "this page is reproduced, episode by episode (exactly on the machine that ran the "
        "benchmark; on another CPU see docs/model_drift.md), by\n\n"
        f"    {evaluate_command}\n",
        f"{SECTIONS[9]}\n",
        f"{START}{analysis}{END}\n",
    ]
    return "\n".join(out)

"""Training's evaluations, in one place: learning-curve points, the env fingerprint and the
final comparison with the baseline.

Curve points and the fingerprint run K seeded episodes (copy j ↔ ``reset(seed=seed + j)``)
and return the episode costs −Σ_t r_t; the final comparison runs ``baselines.evaluate`` on the
seeds EVAL_SEED + j. Both go through the one batched evaluator,
:func:`baselines.rollout.rollout`. Any policy with ``batch(obs (B, N, size)) → forces (B, N, d)``
can be evaluated.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from formation_rl.baseline import baseline_controller
from formation_rl.config import EVAL_SEED, TrainConfig


def episode_costs(policy, cfg: TrainConfig, episodes: int, seed: int = EVAL_SEED) -> np.ndarray:
    """Episode costs −Σr of ``episodes`` seeded episodes of ``cfg``'s env (copy j ↔
    ``reset(seed=seed + j)``), through the batched evaluator :func:`baselines.rollout.rollout`."""
    from baselines.metrics import episode_metrics
    from baselines.rollout import rollout

    traces = rollout(cfg.env_config(), policy, [seed + j for j in range(episodes)])
    return np.array([episode_metrics(t).cost for t in traces])


def env_fingerprint(cfg: TrainConfig) -> list[float]:
    """The baseline's mean and std episode cost on the ``curve_episodes`` curve seeds: stored in
    ``run.json`` so a run trained on a different version of the env (or of its conditions) is
    recognised (``scripts/rl_benchmark.py`` retrains it, ``--resume`` warns)."""
    c = episode_costs(baseline_controller(cfg.env_config()), cfg, cfg.curve_episodes)
    return [float(c.mean()), float(c.std())]


def evaluate_on(policy: str, cfg: TrainConfig, episodes: int, seed: int = EVAL_SEED) -> list:
    """``baselines.evaluate``'s episode metrics of ``policy`` (``"baseline"`` or a run
    directory) on ``episodes`` seeded episodes of ``cfg``'s env (seeds seed, seed + 1, …)."""
    from baselines.evaluate import evaluate

    return evaluate(
        cfg.task,
        cfg.preset,
        episodes=episodes,
        seed=seed,
        policy=policy,
        conditions=cfg.conditions,
        env_kwargs=dict(cfg.env_kwargs),
    )


def saved_config(run: Path) -> TrainConfig:
    """The saved configuration of a run directory (ValueError naming it otherwise)."""
    import json

    from formation_rl.runs import RUN_JSON

    path = Path(run) / RUN_JSON
    try:
        return TrainConfig.from_dict(json.loads(path.read_text())["config"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{run} is not a finished train.py run ({path}: {exc})") from None


def episode_scores(
    policy: str, cfg: TrainConfig, episodes: int, seed: int = EVAL_SEED
) -> tuple[np.ndarray, np.ndarray]:
    """(episode costs, terminated flags) of ``policy`` on ``cfg``'s env, seeds seed, seed + 1, …
    (:func:`evaluate_on`)."""
    ms = evaluate_on(policy, cfg, episodes, seed)
    return np.array([m.cost for m in ms]), np.array([m.terminated for m in ms])


def compare(
    run_dir: Path,
    cfg: TrainConfig,
    episodes: int,
    policies: dict[str, str] | None = None,
    on_policy: Callable[[str], None] | None = None,
) -> tuple[list[dict], list[dict], dict[str, list]]:
    """Metrics of the baseline and the saved run on the same seeded episodes (EVAL_SEED + j),
    via ``baselines.evaluate``: (Markdown cells rows, CSV summary rows, each policy's
    per-episode metrics by label). ``on_policy(label)`` is called before each evaluation."""
    from baselines.metrics import summarise, summary_cells

    policies = policies or {"baseline": "baseline", f"{cfg.algo} {cfg.mode}": str(run_dir)}
    rows, csv_rows, per_episode = [], [], {}
    for label, spec in policies.items():
        if on_policy is not None:
            on_policy(label)
        metrics = evaluate_on(spec, cfg, episodes)
        s = summarise(metrics)
        rows.append({"policy": label, **summary_cells(s)})
        csv_rows.append({"policy": label, **s})
        per_episode[label] = metrics
    return rows, csv_rows, per_episode


def verdict(label: str, metrics: list, reference_label: str, reference: list) -> str:
    """One line: ``label``'s mean episode cost against ``reference_label``'s on the same
    episodes, the relative change Σc/Σb − 1 with its paired bootstrap interval (episodes
    redrawn, ``baselines.statistics.relative_change``) and both termination counts."""
    from baselines.statistics import relative_change

    cost = np.array([m.cost for m in metrics], dtype=float)
    ref = np.array([m.cost for m in reference], dtype=float)
    if cost.shape != ref.shape:
        raise ValueError(
            f"{label} and {reference_label} must be evaluated on the same episodes: "
            f"{cost.size} vs {ref.size}"
        )
    change = relative_change(cost[None], ref[None], reps=2000).interval
    word = "cheaper" if change.point < 0 else "dearer"
    ends = sum(m.terminated for m in metrics), sum(m.terminated for m in reference)
    return (
        f"{label}: episode cost {cost.mean():.4g} against the {reference_label}'s "
        f"{ref.mean():.4g}, {abs(change.point):.1%} {word} "
        f"(95% interval {change.low:+.1%} to {change.high:+.1%}) on the same {cost.size} "
        f"episodes; {ends[0]} vs {ends[1]} terminated early"
    )

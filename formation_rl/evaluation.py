"""Training's evaluations, in one place: learning-curve points, the env fingerprint and the
final comparison with the baseline.

Curve points and the fingerprint run K seeded episodes (copy j ↔ ``reset(seed=seed + j)``)
and return the episode costs −Σ_t r_t; the final comparison runs ``baselines.evaluate`` on the
seeds EVAL_SEED + j. Both go through the one batched evaluator,
:func:`baselines.rollout.rollout`. Any policy with ``batch(obs (B, N, size)) → forces (B, N, d)``
can be evaluated.
"""

from __future__ import annotations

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


def compare(
    run_dir: Path,
    cfg: TrainConfig,
    episodes: int,
    policies: dict[str, str] | None = None,
) -> tuple[list[dict], list[dict]]:
    """Metrics of the baseline and the saved run on the same seeded episodes (EVAL_SEED + j),
    via ``baselines.evaluate``: (Markdown cells rows, CSV summary rows)."""
    from baselines.metrics import summarise, summary_cells

    policies = policies or {"baseline": "baseline", f"{cfg.algo} {cfg.mode}": str(run_dir)}
    rows, csv_rows = [], []
    for label, spec in policies.items():
        s = summarise(evaluate_on(spec, cfg, episodes))
        rows.append({"policy": label, **summary_cells(s)})
        csv_rows.append({"policy": label, **s})
    return rows, csv_rows

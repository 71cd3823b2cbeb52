"""scripts/learned_vs_tuned.py: runs against the paper and the tuned baseline."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rl_helpers import load_script

ROOT = Path(__file__).resolve().parents[2]
RESIDUAL = ROOT / "models" / "distance-hard-residual-seed0"
SEEDS = [1_000_000, 1_000_001]


def _cells(text: str, first: str) -> list[str]:
    row = next(line for line in text.splitlines() if line.startswith(f"| {first} |"))
    return [c.strip() for c in row.strip("|").split("|")]


@pytest.mark.slow
@pytest.mark.skipif(not RESIDUAL.is_dir(), reason="models not shipped")
def test_rows_are_the_baselines_and_the_run_on_the_same_episodes():
    from baselines.passivity import Gains
    from baselines.tuned import episode_costs

    text = load_script("learned_vs_tuned").report([RESIDUAL], episodes=2, seed=SEEDS[0])
    assert text.splitlines()[0] == "### distance / hard, 2 episodes, seeds 1000000…1000001"
    paper = episode_costs("distance", "hard", Gains(), SEEDS)
    tuned = episode_costs("distance", "hard", Gains.tuned("distance", "hard"), SEEDS)
    paper_row, tuned_row = _cells(text, "paper baseline"), _cells(text, "tuned baseline")
    assert float(paper_row[2]) == pytest.approx(paper.mean(), abs=5e-4)
    assert float(tuned_row[2]) == pytest.approx(tuned.mean(), abs=5e-4)
    assert paper_row[5].startswith(f"{paper.sum() / tuned.sum() - 1:+.1%} [")
    run = _cells(text, "ppo residual on paper (β=0)")  # saved before --local-reward: β = 0
    assert run[1] == "0"
    cost = float(run[2]) * 2  # the run's total over the two episodes (rounded mean)
    assert float(run[4].split("%")[0]) / 100 == pytest.approx(cost / paper.sum() - 1, abs=2e-3)
    assert float(run[5].split("%")[0]) / 100 == pytest.approx(cost / tuned.sum() - 1, abs=2e-3)
    assert not np.isclose(paper.sum(), tuned.sum())


def test_bad_input_is_an_error_naming_it(tmp_path, capsys):
    script = load_script("learned_vs_tuned")
    assert script.main([str(tmp_path)]) == 2
    assert capsys.readouterr().err.startswith(f"error: {tmp_path} is not a finished train.py run")
    assert script.main([str(tmp_path), "--episodes", "0"]) == 2
    assert "--episodes must be a positive integer" in capsys.readouterr().err


def test_labels_tell_the_configurations_apart():
    from formation_rl.config import TrainConfig

    label = load_script("learned_vs_tuned").label
    kw = dict(task="distance", conditions="hard")
    names = [
        label(TrainConfig(**kw)),
        label(TrainConfig(**kw, base="tuned")),
        label(TrainConfig(**kw, base="tuned", zero_init=True)),
        label(TrainConfig(**kw, base="tuned", zero_init=True, local_reward=0.0)),
        label(TrainConfig(**kw, base="tuned", zero_init=True, hparams={"gamma": 0.995})),
        label(TrainConfig(**kw, mode="pure")),
    ]
    assert names[:3] == [
        "ppo residual on paper",
        "ppo residual on tuned",
        "ppo residual on tuned + zero init",
    ]
    assert names[3:] == [
        "ppo residual on tuned + zero init (β=0)",
        "ppo residual on tuned + zero init (gamma=0.995)",
        "ppo pure",
    ]

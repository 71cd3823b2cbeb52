"""scripts/termination_scale.py: a collision's charge in the learner's reward units.

Checked on a shipped model against the page's committed data (the same terminated episodes)
and against VecNormalize itself (the share kept is what its clipping lets through)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from rl_helpers import load_script

ROOT = Path(__file__).resolve().parents[2]
#: One collision on the page's episodes; nominal: the hard rows of the page's data predate the
#: current noise stream (tests/formation_rl/test_shipped_models.py)
MODEL = ROOT / "models" / "bearing-nominal-residual-seed1"


@pytest.mark.skipif(not MODEL.is_dir(), reason=f"{MODEL.name} is not shipped")
def test_terminations_match_the_page_and_the_clip_bounds_what_is_kept():
    script = load_script("termination_scale")
    row = script.scale_row(MODEL, script.EPISODES)
    data = ROOT / "docs" / "data" / "rl_benchmark" / "bearing-nominal.csv"
    rows = [
        r for r in csv.DictReader(data.open()) if r["policy"] == "residual" and r["run_seed"] == "1"
    ]
    assert len(rows) == script.EPISODES
    assert row is not None and row["terminated"] == sum(r["terminated"] == "1" for r in rows)
    assert row["clip"] == 10.0 and row["sigma"] > 0
    # VecNormalize keeps every step's |r|/σ_R up to the clip: a share ≤ 1, and < 1 as soon as
    # a terminal reward exceeds the clip
    assert 0 < row["kept"] <= 1
    if np.any(row["terminal"] > row["clip"]):
        assert row["kept"] < 1


def test_no_models_is_a_clear_error(tmp_path, capsys):
    assert load_script("termination_scale").main(["--models", str(tmp_path / "*")]) == 2
    assert "error: no model directory" in capsys.readouterr().err


@pytest.mark.skipif(not MODEL.is_dir(), reason=f"{MODEL.name} is not shipped")
def test_no_episodes_is_a_clear_error(capsys):
    assert load_script("termination_scale").main(["--models", str(MODEL), "--episodes", "0"]) == 2
    assert "error: --episodes must be at least 1, got 0" in capsys.readouterr().err

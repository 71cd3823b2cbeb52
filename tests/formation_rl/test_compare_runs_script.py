"""scripts/compare_runs.py: two groups of runs on the same seeded episodes."""

from __future__ import annotations

from pathlib import Path

import pytest
from rl_helpers import load_script

ROOT = Path(__file__).resolve().parents[2]
MODELS = ROOT / "models"
RESIDUAL, PURE = MODELS / "distance-hard-residual-seed0", MODELS / "distance-hard-pure-seed0"
BEARING = MODELS / "bearing-hard-residual-seed0"


@pytest.mark.skipif(not (RESIDUAL.is_dir() and PURE.is_dir()), reason="models not shipped")
def test_a_run_against_itself_changes_nothing_and_against_another_it_does():
    script = load_script("compare_runs")
    same = script.compare([RESIDUAL], [RESIDUAL], episodes=4, seed=1_000_000).splitlines()
    assert same[0] == "distance / hard, 4 episodes, seeds 1000000…1000003"
    assert "- candidate vs reference (same episodes): IQM Δ +0.0% [+0.0%, +0.0%]" in same
    assert same[-1].endswith("IQM of c/c_ref − 1 +0.0%, cheaper on 0 of 4")
    other = script.compare([RESIDUAL], [PURE], episodes=4, seed=1_000_000)
    rows = [line for line in other.splitlines() if line.startswith("| ")]
    assert [r.split(" | ")[0] for r in rows[1:]] == ["| baseline", f"| {RESIDUAL}", f"| {PURE}"]
    assert "IQM Δ +0.0% [" not in other.splitlines()[-2]


def test_bad_input_is_an_error_naming_it(tmp_path, capsys):
    script = load_script("compare_runs")
    assert script.main(["--reference", str(tmp_path), "--candidate", str(tmp_path)]) == 2
    assert capsys.readouterr().err.startswith(f"error: {tmp_path} is not a finished train.py run")
    assert (
        script.main(["--reference", str(RESIDUAL), "--candidate", str(RESIDUAL), "--episodes", "0"])
        == 2
    )
    assert "--episodes must be a positive integer" in capsys.readouterr().err
    if BEARING.is_dir():
        assert script.main(["--reference", str(RESIDUAL), "--candidate", str(BEARING)]) == 2
        assert "do not share one env" in capsys.readouterr().err

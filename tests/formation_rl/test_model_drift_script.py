"""scripts/model_drift.py: a shipped model against its committed benchmark row."""

from __future__ import annotations

from pathlib import Path

import pytest
from rl_helpers import load_script

ROOT = Path(__file__).resolve().parents[2]
#: a nominal model: the hard rows predate the current noise stream (test_shipped_models.py)
MODEL = ROOT / "models" / "distance-nominal-residual-seed0"


@pytest.mark.skipif(not MODEL.is_dir(), reason=f"{MODEL.name} is not shipped")
def test_a_shipped_model_matches_its_row_and_another_seeds_row_does_not(tmp_path, capsys):
    script = load_script("model_drift")
    d = script.drift(MODEL)
    assert d["terminated"] and d["success"] and d["max"] < 1e-6
    # the same model posing as seed 1: its costs are compared with seed 1's row and differ
    fake = tmp_path / "distance-nominal-residual-seed1"
    fake.mkdir()
    for f in MODEL.iterdir():
        text = f.read_bytes()
        if f.name == "run.json":
            text = text.replace(b'"seed": 0', b'"seed": 1')
        (fake / f.name).write_bytes(text)
    assert script.drift(fake)["max"] > 1e-3
    (fake / "run.json").write_bytes(
        (fake / "run.json").read_bytes().replace(b'"seed": 1', b'"seed": 7')
    )
    with pytest.raises(ValueError, match="has no row for"):
        script.drift(fake)
    assert script.main(["--models", str(MODEL)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == script.HEADER.splitlines()[0] and out[2].startswith(f"| {MODEL.name} |")


def test_no_model_directories_is_an_error(tmp_path, capsys):
    script = load_script("model_drift")
    with pytest.raises(SystemExit) as exc:
        script.main(["--models", str(tmp_path / "none*")])
    assert exc.value.code == 2
    assert "error: no model directories" in capsys.readouterr().err


@pytest.mark.skipif(not MODEL.is_dir(), reason=f"{MODEL.name} is not shipped")
def test_episode_seeds_that_are_not_consecutive_are_an_error(tmp_path, monkeypatch):
    script = load_script("model_drift")
    data = tmp_path / "data"
    data.mkdir()
    src = script.DATA / "distance-nominal.csv"
    lines = src.read_text().splitlines(keepends=True)
    col = lines[0].split(",").index("episode_seed")
    # shift the last episode's seed by 100 in every row
    last = max(int(line.split(",")[col]) for line in lines[1:])
    out = [lines[0]]
    for line in lines[1:]:
        cells = line.split(",")
        if int(cells[col]) == last:
            cells[col] = str(last + 100)
        out.append(",".join(cells))
    (data / "distance-nominal.csv").write_text("".join(out))
    monkeypatch.setattr(script, "DATA", data)
    with pytest.raises(ValueError, match="not consecutive"):
        script.drift(MODEL)

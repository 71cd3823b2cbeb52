"""scripts/barrier_table.py in a reduced form: the section, its goals, and its markers."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location(
        "barrier_table", ROOT / "scripts" / "barrier_table.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_reduced_table_and_splice(tmp_path, monkeypatch):
    mod = _script()
    monkeypatch.setattr(mod, "TASKS", {"distance": None, "angle": None})
    monkeypatch.setattr(mod, "BENCHMARK_CONDITIONS", {"nominal": None, "hard": None})
    monkeypatch.setattr(mod, "EPISODES", 3)
    monkeypatch.setattr(mod, "RANDOM_STARTS", 2)
    doc = tmp_path / "conditions.md"
    doc.write_text(f"before\n{mod.START}\nold\n{mod.END}\nafter\n")
    monkeypatch.setattr(mod, "DOC", doc)
    monkeypatch.setattr(mod, "ROOT", tmp_path)
    assert mod.main(["--no-progress"]) == 0
    text = doc.read_text()
    assert text.startswith("before\n") and text.endswith("after\n") and "old" not in text
    rows = [line for line in text.splitlines() if line.startswith("| distance") or
            line.startswith("| angle")]  # fmt: skip
    assert len(rows) == 2 * 2 + 2  # task × bundle, plus the random starts per task
    assert text.count("**met**") + text.count("**not met**") == 4


def test_a_doc_without_markers_is_an_error(tmp_path, monkeypatch, capsys):
    mod = _script()
    monkeypatch.setattr(mod, "section", lambda progress=True: "x")
    doc = tmp_path / "conditions.md"
    doc.write_text("no markers\n")
    monkeypatch.setattr(mod, "DOC", doc)
    assert mod.main(["--no-progress"]) == 2
    assert "error:" in capsys.readouterr().err

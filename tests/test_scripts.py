"""scripts/benchmark.py in a reduced form: before/after columns, the breakdown and the goals."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _benchmark():
    spec = importlib.util.spec_from_file_location("benchmark", ROOT / "scripts" / "benchmark.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


def _in_git() -> bool:
    if shutil.which("git") is None:
        return False
    done = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True)
    return done.returncode == 0


@pytest.mark.slow
@pytest.mark.skipif(not _in_git(), reason="--before needs a git checkout")
def test_benchmark_reduced_with_before(tmp_path):
    """Every section of the report, with HEAD as the "before" version (so both columns come
    from the same code: their ratios must be close to 1 — only noise separates them)."""
    out = tmp_path / "bench.md"
    args = ["--seconds", "0.05", "--repeats", "1", "--batches", "1", "64"]
    args += ["--sizes", "4", "16", "--before", "HEAD", "--output", str(out)]
    report = _benchmark().main(args)
    text = out.read_text()
    for section in ("Single environments", "Batched", "Threads", "Where the time goes", "Goals"):
        assert f"## {section}" in report, section
    assert "before at `HEAD`" in report and "FormationVectorEnv before" in report
    assert "infos (H^cl, errors, distances) + observations" in report
    assert "PettingZoo dict layer" in report
    assert "--before HEAD" in text
    assert "| numba | 64 |" in report  # the threads table: the compiled pass at 64 copies


def test_benchmark_rejects_bad_arguments():
    bench = _benchmark()
    with pytest.raises(SystemExit):
        bench.main(["--seconds", "0"])
    with pytest.raises(SystemExit):
        bench.main(["--threads", "0"])
    with pytest.raises(SystemExit, match="git archive failed"):
        bench.main(
            [
                "--seconds",
                "0.01",
                "--repeats",
                "1",
                "--batches",
                "1",
                "--sizes",
                "4",
                "--before",
                "no-such-revision-xyz",
                "--no-peers",
            ]
        )


def test_best_of_keeps_the_best_round():
    bench = _benchmark()
    rounds = [
        {"single": 1.0, "split:1:x": 2.0, "vmas:1": None},
        {"single": 3.0, "split:1:x": 1.0, "vmas:1": None},
    ]
    assert bench.best_of(rounds) == {"single": 3.0, "split:1:x": 1.0, "vmas:1": None}


def test_benchmark_script_runs(tmp_path):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "benchmark.py"
    spec = importlib.util.spec_from_file_location("benchmark", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out = tmp_path / "bench.md"
    report = bench.main(
        [
            "--no-peers",
            "--seconds",
            "0.01",
            "--repeats",
            "1",
            "--batches",
            "1",
            "2",
            "--sizes",
            "4",
            "16",
            "--output",
            str(out),
        ]
    )
    text = out.read_text()
    assert "| num_envs |" in report and "exponent p" in report and "Goals" in report
    assert "python scripts/benchmark.py --no-peers" in text


@pytest.mark.parametrize(
    ("installed", "want"),
    [
        (("simple_spread_v3",), "simple_spread_v3"),
        (("simple_spread_v3", "simple_spread_v4"), "simple_spread_v4"),
    ],
)
def test_benchmark_picks_the_newest_installed_mpe2_module(monkeypatch, installed, want):
    """mpe2 1.2.0 renamed simple_spread_v3 to simple_spread_v4: the benchmark takes the newest."""
    import importlib.util
    import pkgutil
    import sys
    import types

    path = Path(__file__).resolve().parents[1] / "scripts" / "benchmark.py"
    spec = importlib.util.spec_from_file_location("benchmark_mpe2", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    fake = types.ModuleType("mpe2")
    fake.__path__ = ["<fake>"]
    monkeypatch.setitem(sys.modules, "mpe2", fake)
    modules = [pkgutil.ModuleInfo(None, name, False) for name in (*installed, "simple_v2")]
    monkeypatch.setattr(pkgutil, "iter_modules", lambda paths: modules)
    assert bench.mpe2_name("simple_spread") == want

"""scripts/train_benchmark.py with a tiny budget: every phase is timed and the report adds up."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "train_benchmark.py"


def _load():
    spec = importlib.util.spec_from_file_location("train_benchmark", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_benchmark_times_every_phase_of_a_tiny_run(capsys):
    bench = _load()
    res = bench.main(
        [
            "--timesteps",
            "256",
            "--cartpole-steps",
            "64",
            "--no-subprocesses",
            "--n-envs",
            "2",
            "--max-steps",
            "16",
            "--eval-episodes",
            "2",
            "--compare-threads",
            "2",
        ]
    )
    sec = res["seconds"]
    for phase in bench.PHASES[:-1]:  # all but "other", the remainder
        assert sec[phase] > 0, phase  # each wrapped method ran and was timed
    assert sec["other"] >= 0  # exclusive times never exceed the wall time
    assert sum(sec.values()) == pytest.approx(res["total"])
    assert res["info"]["num_timesteps"] >= 256 and res["cartpole"] > 0
    out = capsys.readouterr().out
    assert "agent-steps/s" in out and "| update |" in out and "CartPole" in out
    ((_, threads_run),) = res["variants"]
    assert threads_run["info"]["num_timesteps"] == res["info"]["num_timesteps"]
    assert threads_run["info"]["torch_threads"] == 2 and "with 2 torch threads" in out
    same = threads_run["info"]["comparison"] == res["info"]["comparison"]
    assert f"final comparison {'identical' if same else 'different'}" in out


def test_phase_timer_subtracts_nested_calls_and_restores():
    bench = _load()

    class Box:
        def outer(self):
            return self.inner() + 1

        def inner(self):
            return 1

    timer = bench.PhaseTimer()
    timer.wrap(Box, "outer", "a")
    timer.wrap(Box, "inner", "b")
    assert Box().outer() == 2
    assert set(timer.seconds) == {"a", "b"} and min(timer.seconds.values()) >= 0
    timer.restore()
    assert Box.outer.__name__ == "outer" and "timed" not in Box.inner.__qualname__


def test_bad_arguments_exit_with_a_message():
    bench = _load()
    with pytest.raises(SystemExit) as exc:
        bench.main(["--timesteps", "0"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit):
        bench.main(["--n-envs", "0", "--no-subprocesses"])
    for flag in ("--compare-threads", "--torch-threads"):
        with pytest.raises(SystemExit) as exc:
            bench.main([flag, "0", "--no-subprocesses"])
        assert exc.value.code == 2

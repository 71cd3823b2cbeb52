"""The evaluate CLI, the policy loader, run-directory checks and the episode metrics."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from baselines import PassivityController
from baselines.evaluate import evaluate, load_policy, main, make_env
from baselines.metrics import (
    EpisodeMetrics,
    episode_metrics,
    hamiltonian_increase,
    settling_index,
    summarise,
    summary_cells,
)
from baselines.rollout import Trace, rollout
from formation_envs.conditions import Conditions, Failure


# ------------------------------------------------------------------------ metrics
def _trace(fe, ve, h, rewards, effort, dt=0.1, terminated=False, min_distance=None):
    t = Trace(dt=dt, seed=0, rewards=list(rewards), terminated=terminated)
    n = len(fe)
    t.info = {
        "formation_error": list(fe),
        "velocity_error": list(ve),
        "hamiltonian": list(h),
        "control_effort": [0.0, *effort],
        "min_distance": list(min_distance if min_distance is not None else [1.0] * n),
    }
    return t


def test_settling_index_is_the_first_sample_after_which_both_errors_stay_small():
    fe = np.array([1.0, 0.005, 0.02, 0.005, 0.001])
    ve = np.array([1.0, 0.001, 0.001, 0.001, 0.001])
    assert settling_index(fe, ve) == 3
    assert settling_index(fe, np.array([1, 1, 1, 1, 0.02])) is None
    assert settling_index(np.zeros(3), np.zeros(3)) == 0


def test_hamiltonian_increase_reports_the_largest_rise():
    assert hamiltonian_increase([3.0, 2.0, 1.0]) == (True, 0.0)
    ok, rise = hamiltonian_increase([3.0, 2.0, 2.5, 1.0])
    assert not ok and rise == pytest.approx(0.5)
    assert hamiltonian_increase([1.0, 1.0 + 1e-12])[0]  # within H_RTOL·H(0)


def test_episode_metrics_from_a_synthetic_trace():
    tr = _trace(
        fe=[1.0, 0.5, 0.001, 0.0],
        ve=[1.0, 0.1, 0.001, 0.0],
        h=[4.0, 2.0, 1.0, 0.5],
        rewards=[-1.0, -2.0, -0.5],
        effort=[4.0, 1.0, 0.0],
        dt=0.1,
        min_distance=[1.0, 0.2, 0.3, 0.4],
    )
    m = episode_metrics(tr)
    assert m.cost == pytest.approx(3.5)
    assert m.settling_time == pytest.approx(0.2)
    assert m.success and not m.terminated
    assert m.control_energy == pytest.approx(0.5)
    assert m.min_distance == pytest.approx(0.2)
    assert m.hcl_monotone and m.hcl_max_increase == 0.0
    early = episode_metrics(_trace([1, 0], [1, 0], [1, 0], [-1], [1], terminated=True))
    assert early.settling_time is None and not early.success


def test_summary_without_any_settled_episode_has_no_nan():
    m = EpisodeMetrics(1.0, 0.5, 0.5, None, False, False, 1.0, 2.0, True, 0.0, 10, 0.5, 0.5)
    s = summarise([m, m])
    assert s["settled"] == 0 and math.isnan(s["settling_time_mean"])
    cells = summary_cells(s)
    assert cells["settling time [s]"] == "not settled (0/2)"
    assert "nan" not in " ".join(cells.values()).lower()
    with pytest.raises(ValueError, match="at least one"):
        summarise([])


# ------------------------------------------------------------------------ policies, rollouts
def test_load_policy_baseline_and_unknown_names():
    env = make_env("distance", "paper")
    assert isinstance(load_policy("baseline", env), PassivityController)
    with pytest.raises(ValueError, match=r"unknown policy 'ppo'.*baseline"):
        load_policy("ppo", env)
    with pytest.raises(ValueError, match="unknown task"):
        make_env("spring", None)


def test_evaluate_gives_the_metrics_of_the_batched_rollout():
    env = make_env("bearing", None, "noisy", max_steps=60)
    traces = rollout(env, load_policy("baseline", env), [5, 6, 7])
    ms = evaluate(
        "bearing", None, episodes=3, seed=5, conditions="noisy", env_kwargs={"max_steps": 60}
    )
    assert ms == [episode_metrics(t) for t in traces]
    assert ms[0].cost != ms[1].cost  # different seeds, different starts


def test_evaluate_is_reproducible_by_seed():
    a = evaluate("distance", None, episodes=3, seed=4, env_kwargs={"max_steps": 40})
    b = evaluate("distance", None, episodes=3, seed=4, env_kwargs={"max_steps": 40})
    c = evaluate("distance", None, episodes=3, seed=9, env_kwargs={"max_steps": 40})
    assert [m.cost for m in a] == [m.cost for m in b]
    assert [m.cost for m in a] != [m.cost for m in c]


# ------------------------------------------------------------------------ CLI
def test_cli_prints_the_table_and_writes_markdown_and_csv(tmp_path, capsys):
    argv = [
        "--task",
        "distance",
        "--preset",
        "paper",
        "--episodes",
        "2",
        "--seed",
        "0",
        "--no-progress",
        "--out",
        str(tmp_path),
    ]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert out.startswith("| task | preset | conditions | policy | episodes |")
    assert "| distance | paper | default | baseline | 2 |" in out
    assert "100%" in out  # the paper's distance example settles within its horizon
    rows = list(csv.DictReader((tmp_path / "evaluation.csv").open()))
    assert len(rows) == 1 and rows[0]["success_rate"] == "1.0"
    assert len(list(csv.DictReader((tmp_path / "episodes.csv").open()))) == 2
    assert "Generated by `python -m baselines.evaluate" in (tmp_path / "evaluation.md").read_text()


def test_cli_all_tasks_one_table(capsys):
    assert main(["--task", "all", "--episodes", "1", "--max-steps", "5", "--no-progress"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 + 5
    assert [ln.split("|")[1].strip() for ln in lines[2:]] == [
        "displacement",
        "distance",
        "bearing",
        "angle",
        "heterogeneous",
    ]


def test_cli_render_writes_a_gif(tmp_path, capsys):
    gif = tmp_path / "ep.gif"
    argv = [
        "--task",
        "angle",
        "--preset",
        "paper",
        "--episodes",
        "1",
        "--max-steps",
        "6",
        "--no-progress",
        "--render",
        str(gif),
    ]
    assert main(argv) == 0
    frames = iio.imread(gif)
    assert frames.ndim == 4 and frames.shape[0] == 7  # reset frame + one per step


def test_cli_conditions_are_passed_to_the_env_or_rejected_clearly(capsys):
    argv = [
        "--task",
        "distance",
        "--episodes",
        "1",
        "--max-steps",
        "5",
        "--no-progress",
        "--conditions",
        "nominal",
    ]
    try:
        main(argv)
    except SystemExit as exc:  # before the envs grow a conditions= option
        assert "conditions" in str(exc)
    else:
        assert "| distance | random | nominal | baseline |" in capsys.readouterr().out


def _cli_error(capsys, argv) -> str:
    """Run the CLI, expect argparse's exit status 2, return the stderr message."""
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--no-progress"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "error: " in err and "Traceback" not in err
    return err


def test_cli_bad_arguments(capsys):
    assert "unknown task" in _cli_error(capsys, ["--task", "spring"])
    assert "unknown policy" in _cli_error(capsys, ["--task", "distance", "--policy", "ppo"])
    assert "unknown preset" in _cli_error(capsys, ["--task", "bearing", "--preset", "paper_line"])


@pytest.mark.parametrize("episodes", ["0", "-1"])
def test_cli_rejects_a_non_positive_episode_count(capsys, episodes):
    assert "--episodes must be a positive integer" in _cli_error(capsys, ["--episodes", episodes])


def _fake_run(path, run_json="{}", vecnorm: bytes | None = b"", model=True):
    """A run directory's files (contents as given; no model is ever loaded by these tests)."""
    path.mkdir()
    (path / "run.json").write_text(run_json)
    if model:
        (path / "model.zip").write_bytes(b"")
    if vecnorm is not None:
        (path / "vecnormalize.pkl").write_bytes(vecnorm)
    return path


def test_cli_names_an_empty_run_json(tmp_path, capsys):
    run = _fake_run(tmp_path / "run", run_json="")
    err = _cli_error(capsys, ["--task", "distance", "--policy", str(run)])
    assert str(run / "run.json") in err and "empty or not valid JSON" in err


SHIPPED = Path(__file__).resolve().parents[1] / "models" / "distance-hard-residual-seed0"


def _shipped_copy(tmp_path):
    pytest.importorskip("stable_baselines3")
    import shutil

    return Path(shutil.copytree(SHIPPED, tmp_path / "run"))


def test_cli_names_a_missing_vecnormalize(tmp_path, capsys):
    run = _shipped_copy(tmp_path)
    (run / "vecnormalize.json").unlink()
    err = _cli_error(capsys, ["--task", "distance", "--conditions", "hard", "--policy", str(run)])
    assert str(run / "vecnormalize.json") in err and "missing" in err


def test_cli_names_a_corrupt_vecnormalize(tmp_path, capsys):
    run = _shipped_copy(tmp_path)
    (run / "vecnormalize.json").write_bytes(b"not json")
    err = _cli_error(capsys, ["--task", "distance", "--conditions", "hard", "--policy", str(run)])
    assert str(run / "vecnormalize.json") in err and "corrupt" in err


def test_cli_rejects_out_pointing_at_a_file_before_evaluating(tmp_path, capsys, monkeypatch):
    import baselines.evaluate as ev

    monkeypatch.setattr(ev, "evaluate", lambda *a, **k: pytest.fail("evaluated anyway"))
    target = tmp_path / "results.txt"
    target.write_text("")
    err = _cli_error(capsys, ["--task", "distance", "--out", str(target)])
    assert "--out" in err and str(target) in err
    err = _cli_error(capsys, ["--task", "distance", "--out", str(target / "sub")])
    assert "is a file, not a directory" in err


def test_cli_rejects_a_render_file_that_is_no_gif_or_mp4_before_evaluating(
    tmp_path, capsys, monkeypatch
):
    import baselines.evaluate as ev

    monkeypatch.setattr(ev, "evaluate", lambda *a, **k: pytest.fail("evaluated anyway"))
    err = _cli_error(capsys, ["--task", "distance", "--render", str(tmp_path / "out.txt")])
    assert "--render must name a .gif or .mp4 file" in err and "out.txt" in err


def test_evaluate_continues_after_an_agent_is_removed():
    failure = Conditions(failure=Failure(agent=1, time=0.5, mode="removed"))
    a, b = evaluate(
        "displacement",
        "paper",
        episodes=2,
        seed=0,
        conditions=failure,
        env_kwargs={"max_steps": 40},
    )
    assert a.steps == b.steps == 40 and not a.terminated

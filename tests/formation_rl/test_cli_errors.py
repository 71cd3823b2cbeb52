"""Issue 27, item 10: what used to end in a traceback (or exit status 1, or a late failure) is
``error: …`` with exit status 2, and, where it is about an argument, before any work."""

from __future__ import annotations

import errno
import json
import pickle
import shutil
import tempfile
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from rl_helpers import load_script, train_args  # noqa: E402

import baselines.evaluate as ev  # noqa: E402
from formation_rl import runs  # noqa: E402
from formation_rl.cli import main as train_main  # noqa: E402

MODELS = Path(__file__).resolve().parents[2] / "models"
SHIPPED = MODELS / "distance-hard-residual-seed0"
OTHER_TASK = MODELS / "angle-hard-passive-seed0"
EVAL = ["--task", "distance", "--conditions", "hard", "--episodes", "1", "--max-steps", "3"]


def refused(main, argv, capsys, *needles) -> str:
    """``main(argv)`` exits with status 2 and ``error: …`` naming every needle."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "error: " in err and "Traceback" not in err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


@pytest.fixture
def no_episodes(monkeypatch):
    """Fail the test if baselines.evaluate starts running episodes."""

    def forbidden(*args, **kwargs):
        raise AssertionError("episodes ran before the bad input was reported")

    monkeypatch.setattr(ev, "rollout", forbidden)


@pytest.fixture
def read_only(monkeypatch):
    """Every folder refuses new files (as on a read-only file system; root ignores
    permission bits, so the refusal is simulated where the writability probe asks)."""

    def refuse(*args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(tempfile, "TemporaryFile", refuse)


# ------------------------------------------------------------------ paths
def test_train_out_under_a_file_is_refused_before_any_work(tmp_path, capsys, monkeypatch):
    (tmp_path / "afile").write_text("x")
    monkeypatch.setattr("formation_rl.trainer.Trainer.start", _no_work)
    refused(train_main, train_args(tmp_path / "afile" / "sub"), capsys, "afile", "is a file")


def _no_work(*args, **kwargs):
    raise AssertionError("training started before the bad --out was reported")


def test_train_read_only_out_is_refused_before_any_work(tmp_path, capsys, monkeypatch, read_only):
    monkeypatch.setattr("formation_rl.trainer.Trainer.start", _no_work)
    refused(train_main, train_args(tmp_path / "out"), capsys, "--out", "not writable")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("flag", ["--out", "--render"])
def test_evaluate_read_only_outputs_are_refused_first(
    tmp_path, capsys, no_episodes, read_only, flag
):
    target = tmp_path / ("out" if flag == "--out" else "ep.gif")
    refused(ev.main, [*EVAL, flag, str(target)], capsys, flag, "not writable")


@pytest.mark.parametrize("flag", ["--out", "--render"])
def test_evaluate_outputs_under_a_file_are_refused_first(tmp_path, capsys, no_episodes, flag):
    (tmp_path / "afile").write_text("x")
    target = tmp_path / "afile" / ("out" if flag == "--out" else "ep.gif")
    refused(ev.main, [*EVAL, flag, str(target)], capsys, flag, "is a file")


def test_evaluate_full_disk_is_an_error(tmp_path, capsys, monkeypatch):
    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "out"))

    monkeypatch.setattr(ev, "write_csv", full)
    refused(ev.main, [*EVAL, "--out", str(tmp_path / "out")], capsys, "No space left")


def test_train_full_disk_is_an_error(tmp_path, capsys, monkeypatch):
    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", "model.pt")

    monkeypatch.setattr("formation_rl.artifacts.save_model", full)
    refused(train_main, train_args(tmp_path / "out"), capsys, "No space left")


@pytest.mark.parametrize("flag", ["--doc", "--runs", "--export-models"])
def test_rl_benchmark_paths_under_a_file_are_refused_first(tmp_path, capsys, flag):
    bench = load_script("rl_benchmark")
    (tmp_path / "afile").write_text("x")
    args = {"--doc": tmp_path / "d" / "p.md", "--runs": tmp_path / "r", "--export-models": None}
    args[flag] = tmp_path / "afile" / "sub" / ("p.md" if flag == "--doc" else "x")
    argv = [a for k, v in args.items() if v is not None for a in (k, str(v))]
    refused(bench.main, [*argv, "--report-only"], capsys, flag, "is a file")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


# ------------------------------------------------------------------ damaged run directories
def _copy(tmp_path) -> Path:
    return Path(shutil.copytree(SHIPPED, tmp_path / "run"))


def _edit_run(run: Path, edit) -> None:
    info = json.loads((run / runs.RUN_JSON).read_text())
    edit(info)
    (run / runs.RUN_JSON).write_text(json.dumps(info))


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _retag(path: Path, algo: str) -> None:
    state = torch.load(path, weights_only=True)
    torch.save({**state, "algo": algo}, path)


DAMAGE = {
    "truncated model": (lambda r: _truncate(r / runs.MODEL_FILE), runs.MODEL_FILE),
    "empty model": (lambda r: (r / runs.MODEL_FILE).write_bytes(b""), runs.MODEL_FILE),
    "model of None": (lambda r: torch.save(None, r / runs.MODEL_FILE), runs.MODEL_FILE),
    "statistics of None": (
        lambda r: (r / runs.VECNORM_FILE).write_bytes(pickle.dumps(None)),
        runs.VECNORM_FILE,
    ),
    "statistics null": (lambda r: (r / runs.VECNORM_FILE).write_text("null"), runs.VECNORM_FILE),
    "truncated statistics": (lambda r: _truncate(r / runs.VECNORM_FILE), runs.VECNORM_FILE),
    "another task's statistics": (
        lambda r: shutil.copy(OTHER_TASK / runs.VECNORM_FILE, r / runs.VECNORM_FILE),
        "another task or mode",
    ),
    "another task's model": (
        lambda r: shutil.copy(OTHER_TASK / runs.MODEL_FILE, r / runs.MODEL_FILE),
        "does not fit",
    ),
    "missing obs_size": (lambda r: _edit_run(r, lambda i: i.pop("obs_size")), "obs_size"),
    "missing config key": (lambda r: _edit_run(r, lambda i: i["config"].pop("task")), "task"),
    "config of wrong type": (
        lambda r: _edit_run(r, lambda i: i["config"].update(n_envs="eight")),
        runs.RUN_JSON,
    ),
    "sac on a ppo model": (
        lambda r: _edit_run(r, lambda i: i["config"].update(algo="sac")),
        "holds a 'ppo' model; the run says 'sac'",
    ),
    "sac-tagged ppo weights": (
        lambda r: (
            _edit_run(r, lambda i: i["config"].update(algo="sac")),
            _retag(r / runs.MODEL_FILE, "sac"),
        ),
        "a sac model has",
    ),
    "no final files, no checkpoint": (
        lambda r: [(r / n).unlink() for n in (runs.MODEL_FILE, runs.VECNORM_FILE)],
        "neither a finished final",
    ),
}


@pytest.mark.parametrize("case", list(DAMAGE))
def test_a_damaged_run_directory_is_named_before_any_episode(tmp_path, capsys, no_episodes, case):
    damage, needle = DAMAGE[case]
    run = _copy(tmp_path)
    damage(run)
    refused(ev.main, [*EVAL, "--policy", str(run)], capsys, needle)


def test_a_run_of_another_task_is_refused_for_every_group(capsys, no_episodes):
    """The run fits the first task named but not the second: refused before any episode."""
    argv = ["--task", "distance", "angle", "--conditions", "hard", "--policy", str(SHIPPED)]
    refused(ev.main, argv, capsys, "trained on the distance task, not angle")


def test_rl_benchmark_full_disk_is_an_error(tmp_path, capsys, monkeypatch):
    bench = load_script("rl_benchmark")

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "d" / "x.csv"))

    monkeypatch.setattr(bench.report, "write_episodes", full)
    argv = ["--runs", str(tmp_path / "r"), "--doc", str(tmp_path / "d" / "p.md")]
    argv += ["--tasks", "distance", "--conditions", "hard", "--episodes", "1"]
    argv += ["--max-steps", "3", "--no-diagnostics", "--report-only", "--allow-missing"]
    refused(bench.main, argv, capsys, "No space left")


def test_report_only_refuses_to_rebuild_committed_results_from_nothing(tmp_path, capsys):
    """A fresh clone has no runs: --report-only must not overwrite the committed page and its
    data with a report of the baseline alone (issue 27, item 3)."""
    bench = load_script("rl_benchmark")
    doc = tmp_path / "docs" / "rl_benchmark.md"
    data = bench.episodes_csv(doc, "distance", "hard")
    data.parent.mkdir(parents=True)
    doc.write_text("committed page")
    data.write_text("committed rows")
    argv = ["--runs", str(tmp_path / "runs"), "--doc", str(doc), "--report-only"]
    argv += ["--tasks", "distance", "--conditions", "hard"]
    refused(
        bench.main, argv, capsys, "--report-only: 9 of 9 runs are not finished", "--allow-missing"
    )
    assert doc.read_text() == "committed page" and data.read_text() == "committed rows"


@pytest.mark.parametrize(
    ("extra", "needles"),
    [
        (["--neighbours", "x"], ("neighbours must be an integer",)),
        (["--neighbours", "9"], ("neighbours must lie in 0..3",)),
        (["--collisions", "all"], ("--collisions", "invalid choice")),
        (["--policy", "barrier", "--neighbours", "0"], ("neighbours=k",)),
    ],
)
def test_evaluate_bad_proximity_options_are_named(extra, needles, capsys, no_episodes):
    refused(ev.main, [*EVAL, *extra], capsys, *needles)


def test_train_barrier_without_a_baseline_is_refused(tmp_path, capsys):
    argv = train_args(tmp_path / "run", "--mode", "pure", "--barrier")
    refused(train_main, argv, capsys, "--barrier", "--mode residual or passive")

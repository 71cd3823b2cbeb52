"""Run directories can be trusted (issue 27): loading one executes nothing from it, a run has
one writer, a crash at any point of the final save leaves a loadable run, and every failure
is ``error: …`` with exit status 2."""

from __future__ import annotations

import base64
import json
import os
import pickle
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from rl_helpers import train_args  # noqa: E402

from formation_rl import artifacts, runs  # noqa: E402
from formation_rl.cli import main as train_main  # noqa: E402
from formation_rl.policy import load_run_policy  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
#: baselines.evaluate arguments matching the tiny runs (displacement, hard).
EVAL = ["--task", "displacement", "--conditions", "hard", "--episodes", "1", "--max-steps", "5"]


class Payload:
    """Unpickling this creates ``marker`` (as ``os.system`` would run anything)."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def hostile_bytes(marker: Path) -> bytes:
    return pickle.dumps(Payload(marker))


def hostile_zip(path: Path, marker: Path) -> None:
    """An SB3 model.zip whose ``data`` carries a cloudpickled payload (run by SB3's load)."""
    blob = base64.b64encode(hostile_bytes(marker)).decode()
    data = {"policy_class": {":type:": "<class 'abc.ABCMeta'>", ":serialized:": blob}}
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("data", json.dumps(data))
        zf.writestr("_stable_baselines3_version", "2.9.2")


def poison(run: Path, marker: Path, keep: tuple[str, ...] = ()) -> None:
    """Replace every file of ``run`` (checkpoints too) but ``keep`` by a pickle payload: a
    torch file whose pickle calls os.system for the weights, raw pickles elsewhere, and SB3's
    legacy files beside them (model.zip with a payload in ``data``)."""
    for path in sorted(p for p in run.rglob("*") if p.is_file()):
        if path.name in keep or path.name in (runs.LATEST, runs.LOCK_FILE):
            continue
        if path.name == runs.MODEL_FILE:
            torch.save({"format": 1, "x": Payload(marker)}, path)
        else:
            path.write_bytes(hostile_bytes(marker))
    for folder in [run, *(run / runs.CHECKPOINTS).glob("step_*")]:
        hostile_zip(folder / "model.zip", marker)
        (folder / "vecnormalize.pkl").write_bytes(hostile_bytes(marker))
        (folder / "replay_buffer.pkl").write_bytes(hostile_bytes(marker))


@pytest.fixture
def hostile(ppo_run, tmp_path):
    """A copy of a finished tiny run, and the marker file a payload would create."""
    run = tmp_path / "run"
    shutil.copytree(ppo_run[0], run)
    return run, tmp_path / "PWNED"


def test_the_payloads_are_live(tmp_path):
    """Control: these payloads do run code when unpickled, so the tests below can fail."""
    marker = tmp_path / "m1"
    pickle.loads(hostile_bytes(marker))
    assert marker.exists()
    marker2 = tmp_path / "m2"
    hostile_zip(tmp_path / "model.zip", marker2)
    from stable_baselines3.common.save_util import load_from_zip_file

    load_from_zip_file(tmp_path / "model.zip")
    assert marker2.exists()


def _cli(argv_main, argv, capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        argv_main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "error: " in err and "Traceback" not in err
    return err


@pytest.mark.parametrize(
    ("keep", "named"),
    [
        ((), runs.RUN_JSON),  # even run.json is a pickle: nothing gets past it
        ((runs.RUN_JSON,), runs.MODEL_FILE),  # a valid run.json: the weights are refused
        ((runs.RUN_JSON, runs.MODEL_FILE), runs.VECNORM_FILE),
    ],
)
def test_evaluate_and_load_run_policy_never_run_the_directorys_code(hostile, capsys, keep, named):
    from baselines.evaluate import main as evaluate_main

    run, marker = hostile
    poison(run, marker, keep)
    with pytest.raises(ValueError, match=named):
        load_run_policy(run)
    err = _cli(evaluate_main, [*EVAL, "--policy", str(run)], capsys)
    assert named in err
    assert not marker.exists()


def test_resume_never_runs_the_directorys_code(hostile, capsys):
    run, marker = hostile
    poison(run, marker, keep=(runs.RUN_JSON, runs.STATE_FILE))
    err = _cli(train_main, ["--resume", str(run), "--timesteps", "4096", "--no-progress"], capsys)
    assert runs.MODEL_FILE in err and "checkpoint" in err
    poison(run, marker, keep=(runs.RUN_JSON,))
    err = _cli(train_main, ["--resume", str(run), "--timesteps", "4096", "--no-progress"], capsys)
    assert runs.STATE_FILE in err
    assert not marker.exists()


def test_a_legacy_directory_is_loaded_only_when_asked(hostile, capsys):
    """SB3's pickles of an older run: refused by default with a message that says why; with
    ``allow_pickle=True`` they are unpickled (and a payload runs: the flag means trust)."""
    from baselines.evaluate import main as evaluate_main

    run, marker = hostile
    poison(run, marker, keep=(runs.RUN_JSON,))
    for name in (runs.MODEL_FILE, runs.VECNORM_FILE):
        (run / name).unlink()
    shutil.rmtree(run / runs.CHECKPOINTS)
    with pytest.raises(ValueError, match="pickled model.zip and vecnormalize.pkl"):
        load_run_policy(run)
    err = _cli(evaluate_main, [*EVAL, "--policy", str(run)], capsys)
    assert "--unsafe-pickle" in err
    assert not marker.exists()
    with pytest.warns(artifacts.UnsafePickleWarning), pytest.raises(ValueError):
        load_run_policy(run, allow_pickle=True)
    assert marker.exists()  # the user asked for it


# ------------------------------------------------------------------ one writer
def _train_cmd(out: Path, *extra: str) -> list[str]:
    return [sys.executable, str(ROOT / "train.py"), *train_args(out, *extra)]


def test_a_locked_run_directory_is_refused_before_any_work(tmp_path):
    out = tmp_path / "run"
    with runs.lock_run(out):
        r = subprocess.run(_train_cmd(out), capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2, r.stderr
    assert f"error: {out} is being written by another process (pid {os.getpid()})" in r.stderr
    assert sorted(p.name for p in out.iterdir()) == [runs.LOCK_FILE]


@pytest.mark.slow
def test_two_trainings_into_one_out(tmp_path):
    """Two train.py processes started together into one --out: one trains, the other stops
    with ``error:`` and exit status 2; the run is finished with one monotone curve."""
    out = tmp_path / "run"
    cmd = _train_cmd(out, "--overwrite")
    procs = [subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.PIPE, text=True) for _ in "ab"]
    results = [(p.wait(timeout=600), p.stderr.read()) for p in procs]
    codes = sorted(code for code, _ in results)
    assert codes == [0, 2], results
    err = next(e for code, e in results if code == 2)
    assert "error: " in err and "Traceback" not in err
    assert "being written by another process" in err or "already holds" in err
    assert runs.read_run(out)["status"] == "done"
    steps = [r["timesteps"] for r in runs.read_csv(out / runs.CURVE_FILE)]
    assert steps == sorted(steps)
    load_run_policy(out)


# ------------------------------------------------------------------ crash-safe final save
class Crash(BaseException):
    """A simulated kill (not an Exception: nothing may catch it)."""


def _crash_on(monkeypatch, owner, name: str, call: int, before: bool = True) -> None:
    """Make ``owner.name`` kill the process at its ``call``-th call (1-based)."""
    real = getattr(owner, name)
    count = {"n": 0}

    def wrapped(*args, **kwargs):
        count["n"] += 1
        if count["n"] == call and before:
            raise Crash(name)
        out = real(*args, **kwargs)
        if count["n"] == call:
            raise Crash(name)
        return out

    monkeypatch.setattr(owner, name, wrapped)


def _half_written_checkpoint(monkeypatch) -> None:
    """The final checkpoint dies after its model, before its statistics."""
    real = artifacts.save_vecnormalize
    state = {"n": 0}

    def dying(vn, path):
        state["n"] += 1
        if state["n"] == 2:  # the 2nd checkpoint of the continued run: the final one
            Path(path).write_bytes(b"")  # what a non-atomic write would leave
            raise Crash("final checkpoint")
        real(vn, path)

    monkeypatch.setattr(artifacts, "save_vecnormalize", dying)


CRASHES = {
    "final checkpoint": _half_written_checkpoint,
    "before the final model": lambda mp: _crash_on(mp, runs, "atomic_copy", 1),
    "between model and statistics": lambda mp: _crash_on(mp, runs, "atomic_copy", 2),
    "before run.json": lambda mp: _crash_on(mp, runs, "atomic_copy", 2, before=False),
}


@pytest.mark.parametrize("point", list(CRASHES))
def test_a_crash_in_the_final_save_leaves_a_loadable_run(ppo_run, tmp_path, monkeypatch, point):
    """Continuing a finished run (1024 → 2048 steps, checkpoints every 512) and dying at each
    point of the final save: the run still loads (the final model if it was complete and
    untouched, else the newest complete checkpoint), and the earlier finished model is never
    lost before the new one is complete."""
    out = tmp_path / "run"
    shutil.copytree(ppo_run[0], out)
    old_model = (out / runs.MODEL_FILE).read_bytes()
    CRASHES[point](monkeypatch)
    with pytest.raises(Crash):
        train_main(["--resume", str(out), "--timesteps", "2048", "--no-progress", "--no-eval"])
    monkeypatch.undo()
    folder = runs.model_dir(out)
    assert folder == runs.latest_checkpoint(out)  # status is not "done": a checkpoint
    steps = runs.read_checkpoint(folder, off_policy=False)["num_timesteps"]
    if point == "final checkpoint":
        assert steps == 1536 and (out / runs.MODEL_FILE).read_bytes() == old_model
    else:
        assert steps == 2048  # the new final state is complete in its checkpoint
    load_run_policy(out)
    # a resume to the same target completes the run (the final save, if nothing else)
    train_main(["--resume", str(out), "--timesteps", "2048", "--no-progress", "--no-eval"])
    assert runs.read_run(out)["status"] == "done" and runs.model_dir(out) == out
    assert runs.read_run(out)["num_timesteps"] == 2048
    load_run_policy(out)


@pytest.mark.slow
@pytest.mark.parametrize("fraction", [0.5, 0.8, 0.95])
def test_sigkill_at_any_moment_leaves_a_run_that_loads_or_resumes(tmp_path, fraction):
    """A real SIGKILL of train.py at a moment spread over a measured run's length: whatever
    was written is a run whose policy loads (the final model or a checkpoint) or, killed
    before its first checkpoint, one that ``--resume`` refuses with ``error:``; a resume
    then finishes it."""
    import signal
    import time

    reference = tmp_path / "reference"
    t0 = time.monotonic()
    subprocess.run(_train_cmd(reference), cwd=ROOT, check=True, capture_output=True)
    length = time.monotonic() - t0
    out = tmp_path / "run"
    proc = subprocess.Popen(_train_cmd(out), cwd=ROOT, stderr=subprocess.DEVNULL)
    time.sleep(length * fraction)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    if not runs.is_run_dir(out):
        return  # killed before anything was written
    resume = [*_train_cmd(out)[:2], "--resume", str(out), "--no-progress", "--no-eval"]
    if runs.latest_checkpoint(out) is None:
        r = subprocess.run(resume, cwd=ROOT, capture_output=True, text=True)
        assert r.returncode == 2 and "error: " in r.stderr and "Traceback" not in r.stderr
        return
    load_run_policy(out)
    if runs.read_run(out)["status"] != "done":
        subprocess.run(resume, cwd=ROOT, check=True, capture_output=True)
    assert runs.read_run(out)["status"] == "done"
    load_run_policy(out)

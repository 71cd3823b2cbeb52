"""formation_rl.runs: the run directory's files, atomic checkpoints and their checks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from formation_rl import artifacts, runs


def write_fake_model(folder, steps=0):
    """A model.pt and vecnormalize.json of the safe format (no real network)."""
    import torch

    counters = {k: 0 for k in artifacts.COUNTERS} | {"num_timesteps": steps}
    state = {"format": 1, "algo": "ppo", "params": {"policy": {}}, "variables": {}}
    torch.save(state | {"counters": counters}, folder / runs.MODEL_FILE)
    rms = {"mean": [0.0, 1.0], "var": [1.0, 2.0], "count": 3.0}
    doc = {"format": 1, "obs_rms": rms, "ret_rms": {"mean": 0.0, "var": 1.0, "count": 2.0}}
    settings = {"clip_obs": 10.0, "clip_reward": 10.0, "gamma": 0.99, "epsilon": 1e-8}
    doc |= settings | {"norm_obs": True, "norm_reward": True, "returns": []}
    (folder / runs.VECNORM_FILE).write_text(json.dumps(doc))


def _fake_checkpoint(out, steps, replay=False):
    state = {k: 0 for k in runs.STATE_KEYS} | {"num_timesteps": steps, "config": {}}

    def save(tmp):
        write_fake_model(tmp, steps)
        if replay:
            (tmp / runs.REPLAY_FILE).write_bytes(b"buffer")

    return runs.save_checkpoint(out, steps, save, state)


def test_checkpoints_are_atomic_and_pruned(tmp_path):
    assert runs.latest_checkpoint(tmp_path) is None
    for steps in (10, 20, 30):
        ckpt = _fake_checkpoint(tmp_path, steps)
    assert runs.latest_checkpoint(tmp_path) == ckpt == tmp_path / "checkpoints/step_000000000030"
    kept = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert kept == ["LATEST", "step_000000000020", "step_000000000030"]  # KEEP_CHECKPOINTS = 2
    assert runs.read_checkpoint(ckpt, off_policy=False)["num_timesteps"] == 30
    with pytest.raises(ValueError, match="replay_buffer.npz is missing"):
        runs.read_checkpoint(ckpt, off_policy=True)
    # a checkpoint whose state.json was never written is not "complete"
    (ckpt / runs.STATE_FILE).unlink()
    assert runs.latest_checkpoint(tmp_path) is None


@pytest.mark.parametrize(
    "state, match",
    [
        ("{", "state.json is corrupt"),
        (json.dumps({"num_timesteps": 1}), "missing"),
        (json.dumps({k: 0 for k in runs.STATE_KEYS} | {"num_timesteps": -3}), "num_timesteps"),
    ],
)
def test_corrupt_state_is_named(tmp_path, state, match):
    ckpt = _fake_checkpoint(tmp_path, 5)
    (ckpt / runs.STATE_FILE).write_text(state)
    with pytest.raises(ValueError, match=match):
        runs.read_checkpoint(ckpt, off_policy=False)


def test_fresh_out_checks_touch_nothing(tmp_path):
    runs.check_fresh_out(tmp_path / "new", overwrite=False)
    assert not (tmp_path / "new").exists()
    (tmp_path / "f").write_text("x")
    with pytest.raises(ValueError, match="is a file"):
        runs.check_fresh_out(tmp_path / "f", overwrite=True)
    run = tmp_path / "run"
    run.mkdir()
    (run / runs.RUN_JSON).write_text(json.dumps({"config": {}}))
    with pytest.raises(ValueError, match="already holds a training run"):
        runs.check_fresh_out(run, overwrite=False)
    runs.check_fresh_out(run, overwrite=True)
    (run / "mine.txt").write_text("keep")
    runs.clear_run(run)
    assert [p.name for p in run.iterdir()] == ["mine.txt"]


def test_read_run_rejects_non_runs(tmp_path):
    with pytest.raises(ValueError, match="not a training run directory"):
        runs.read_run(tmp_path)
    (tmp_path / runs.RUN_JSON).write_text("[1]")
    with pytest.raises(ValueError, match="run.json is corrupt"):
        runs.read_run(tmp_path)


def test_csv_logs_append_truncate_and_read(tmp_path):
    path = tmp_path / "log.csv"
    runs.append_csv(path, ["timesteps", "cost"], [(1, 2.0), (5, 3.0)])
    runs.append_csv(path, ["timesteps", "cost"], [(9, 4.0)])
    assert runs.read_csv(path) == [
        {"timesteps": 1.0, "cost": 2.0},
        {"timesteps": 5.0, "cost": 3.0},
        {"timesteps": 9.0, "cost": 4.0},
    ]
    runs.truncate_csv(path, "timesteps", 5)
    assert [r["timesteps"] for r in runs.read_csv(path)] == [1.0, 5.0]
    assert runs.read_csv(tmp_path / "absent.csv") == []


def test_export_copies_only_the_final_policy(tmp_path):
    """export_run: model, statistics and run.json of a finished run, under its shipped name."""
    from formation_envs.errors import FormationError

    run = tmp_path / "runs" / "x"
    (run / runs.CHECKPOINTS).mkdir(parents=True)
    config = {"task": "bearing", "conditions": "hard", "mode": "passive", "seed": 2}
    runs.write_run(run, {"config": config, "status": "running"})
    for name in (runs.MODEL_FILE, runs.VECNORM_FILE, runs.CURVE_FILE):
        (run / name).write_bytes(name.encode())
    with pytest.raises(FormationError, match="not finished"):
        runs.export_run(run, tmp_path / "models")
    runs.write_run(run, {"config": config, "status": "done"})
    dest = runs.export_run(run, tmp_path / "models")
    assert dest == tmp_path / "models" / "bearing-hard-passive-seed2"
    assert sorted(p.name for p in dest.iterdir()) == sorted(runs.EXPORT_FILES)
    for name in runs.EXPORT_FILES:
        assert (dest / name).read_bytes() == (run / name).read_bytes()


@pytest.mark.parametrize("task", ["../../escaped", "..", "a/b", "/abs", "x\\y", ""])
def test_export_never_leaves_the_export_root(tmp_path, task):
    """A run.json whose config names a path (issue 27, item 11) is refused; nothing is
    written outside the export root."""
    from formation_envs.errors import FormationError

    run = tmp_path / "deep" / "runs" / "x"
    run.mkdir(parents=True)
    config = {"task": task, "conditions": "hard", "mode": "passive", "seed": 2}
    runs.write_run(run, {"config": config, "status": "done"})
    for name in (runs.MODEL_FILE, runs.VECNORM_FILE):
        (run / name).write_bytes(b"x")
    root = tmp_path / "deep" / "models"
    before = sorted(p for p in tmp_path.rglob("*"))
    with pytest.raises(FormationError, match="cannot be exported"):
        runs.export_run(run, root)
    assert sorted(p for p in tmp_path.rglob("*")) == before


def test_a_latest_marker_never_points_out_of_checkpoints(tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / runs.STATE_FILE).write_text("{}")
    (tmp_path / runs.CHECKPOINTS).mkdir()
    (tmp_path / runs.CHECKPOINTS / runs.LATEST).write_text("../elsewhere")
    assert runs.latest_checkpoint(tmp_path) is None


def test_the_lock_has_one_holder_and_names_it(tmp_path):
    import os
    import subprocess
    import sys

    out = tmp_path / "run"
    with runs.lock_run(out):
        runs.check_unlocked(out)  # the holder itself may go on writing
        other = f"from formation_rl import runs; runs.check_unlocked({str(out)!r})"
        r = subprocess.run([sys.executable, "-c", other], capture_output=True, text=True)
        assert r.returncode != 0
        assert f"is being written by another process (pid {os.getpid()})" in r.stderr
    runs.check_unlocked(out)  # released
    with runs.lock_run(out):  # and taken again
        pass
    assert [p.name for p in out.iterdir()] == [runs.LOCK_FILE]
    runs.check_fresh_out(out, overwrite=False)  # a lock file alone is no run


def test_a_lock_dies_with_its_process(tmp_path):
    """SIGKILL releases the lock: no stale lock to clean up."""
    import signal
    import subprocess
    import sys

    out = tmp_path / "run"
    code = (
        "import sys, time; from formation_rl import runs\n"
        f"with runs.lock_run({str(out)!r}):\n    print('locked', flush=True); time.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"
        with pytest.raises(runs.RunLockedError, match=f"pid {proc.pid}"):
            runs.check_unlocked(out)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    runs.check_unlocked(out)


def test_writable_checks_name_the_blocking_path(tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(ValueError, match="afile.* is a file"):
        runs.check_writable(tmp_path / "afile" / "sub", "--out")
    runs.check_writable(tmp_path / "new" / "deeper", "--out")
    assert not (tmp_path / "new").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]  # the probe file is gone


def test_writable_checks_catch_a_read_only_folder(tmp_path, monkeypatch):
    """The probe really writes: a folder that refuses a new file (read-only file system,
    permissions; simulated, as root ignores permission bits) is named."""
    import tempfile

    def refuse(*args, **kwargs):
        raise OSError(30, "Read-only file system")

    monkeypatch.setattr(tempfile, "TemporaryFile", refuse)
    with pytest.raises(ValueError, match="is not writable.*Read-only"):
        runs.check_writable(tmp_path / "out", "--out")


def test_model_dir_is_the_final_model_only_once_the_run_is_done(tmp_path):
    """An interrupted final save (status still "running", final files partial) loads the
    newest complete checkpoint instead."""
    ckpt = _fake_checkpoint(tmp_path, 7)
    runs.write_run(tmp_path, {"config": {}, "status": "running"})
    (tmp_path / runs.MODEL_FILE).write_bytes(b"")  # a save that was cut off
    assert runs.model_dir(tmp_path) == ckpt
    write_fake_model(tmp_path, 9)
    assert runs.model_dir(tmp_path) == ckpt  # complete files, but run.json not yet "done"
    runs.write_run(tmp_path, {"config": {}, "status": "done"})
    assert runs.model_dir(tmp_path) == tmp_path
    assert runs.model_dir(tmp_path, checkpoint=True) == ckpt


def test_model_dir_refuses_pickles_by_default(tmp_path):
    runs.write_run(tmp_path, {"config": {}, "status": "done"})
    for name in runs.LEGACY_FILES[:2]:
        (tmp_path / name).write_bytes(b"x")
    with pytest.raises(ValueError, match="pickled model.zip and vecnormalize.pkl.*allow_pickle"):
        runs.model_dir(tmp_path)
    assert runs.legacy_dir(tmp_path) == tmp_path


def test_model_and_statistics_round_trip_exactly(tmp_path):
    """vecnormalize.json keeps SB3 VecNormalize's float64 statistics bit for bit."""
    from stable_baselines3.common.running_mean_std import RunningMeanStd

    rng = np.random.default_rng(0)

    class VN:  # SB3 VecNormalize's instance attributes
        def __init__(self, shape=(5,)):
            self.obs_rms, self.ret_rms = RunningMeanStd(shape=shape), RunningMeanStd(shape=())
            self.clip_obs, self.clip_reward, self.gamma, self.epsilon = 10.0, 7.5, 0.99, 1e-8
            self.norm_obs, self.norm_reward, self.num_envs = True, True, 3
            self.returns = np.zeros(3)

    vn = VN()
    vn.obs_rms.update(rng.standard_normal((100, 5)) * 1e3)
    vn.ret_rms.update(rng.standard_normal(50) / 7)
    artifacts.save_vecnormalize(vn, tmp_path / "vn.json")
    stats = artifacts.read_vecnormalize(tmp_path / "vn.json")
    other = VN()
    other.clip_reward = 1.0
    artifacts.apply_vecnormalize(other, stats, tmp_path / "vn.json")
    for key in ("obs_rms", "ret_rms"):
        for attr in ("mean", "var", "count"):
            a, b = getattr(getattr(vn, key), attr), getattr(getattr(other, key), attr)
            assert np.array_equal(a, b)
    assert other.clip_reward == 7.5
    wrong = VN(shape=(4,))
    with pytest.raises(ValueError, match="vn.json holds statistics of observations shaped"):
        artifacts.apply_vecnormalize(wrong, stats, tmp_path / "vn.json")

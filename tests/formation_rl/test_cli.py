"""formation_rl.cli (train.py): the main job's defaults, and every bad argument is
``error: …`` with exit status 2 before any work is done (nothing created or changed on disk)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

from rl_helpers import train_args  # noqa: E402

from formation_rl.cli import config_from_args, main, parse_args  # noqa: E402
from formation_rl.config import MAIN_TIMESTEPS  # noqa: E402
from formation_rl.runs import default_run_dir  # noqa: E402


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """Every path under ``root`` with its size and modification time."""
    if not root.exists():
        return {}
    return {
        str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in sorted(root.rglob("*"))
    }


def _refused(argv, capsys, *needles) -> str:
    """Run train.py with ``argv``: it must exit with status 2 and print ``error: …`` with
    every needle."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "error: " in err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


def test_main_job_defaults():
    cfg = config_from_args(parse_args([]))
    assert (cfg.task, cfg.conditions, cfg.algo, cfg.mode) == ("distance", "hard", "ppo", "residual")
    assert cfg.timesteps == MAIN_TIMESTEPS and not cfg.centralised
    assert cfg.eval_episodes >= 20
    assert str(default_run_dir(cfg.name)) == "runs/distance-hard-ppo-residual-seed0"


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--n-envs", "0"], "--n-envs must be a positive integer"),
        (["--timesteps", "-5"], "--timesteps must be a positive integer"),
        (["--mode", "pure", "--augment"], "needs --mode residual"),
        (["--hp", "n_stepz=3"], "unknown --hp keys"),
        (["--task", "circle"], "unknown task"),
        (["--conditions", "stormy", "--timesteps", "8"], "unknown conditions"),
        # issue 11: each of these used to fail late (or not at all) with a foreign message
        (["--max-steps", "0"], "--max-steps"),
        (["--preset", "bogus"], "--preset"),
        (["--residual-scale", "-1"], "--residual-scale"),
        (["--mode", "pure", "--residual-scale", "5"], "--residual-scale"),
        (["--hp", "n_steps=0"], "--hp n_steps"),
        (["--hp", "gamma=abc"], "--hp gamma"),
        (["--hp", "net_arch=[64, 0]"], "--hp net_arch"),
        (["--algo", "td3", "--hp", "log_std_init=-2"], "unknown --hp keys"),
        (["--stop-after", "0"], "--stop-after"),
        (["--local-reward", "1.5"], "--local-reward: local_reward must be a number in [0, 1]"),
        (["--local-reward", "nan"], "--local-reward: local_reward must be a number"),
        (["--local-reward", "0.5", "--centralised"], "--local-reward splits the reward"),
        (["--stagger", "--centralised"], "--stagger spreads the copies"),
        (["--torch-threads", "0"], "--torch-threads must be a positive integer"),
    ],
)
def test_bad_arguments_are_clear_errors_before_any_work(tmp_path, capsys, argv, needle):
    out = tmp_path / "x"
    _refused([*argv, "--out", str(out), "--no-progress", "--no-eval"], capsys, needle)
    assert not out.exists()


def test_out_pointing_at_a_file_is_refused(tmp_path, capsys):
    out = tmp_path / "a_file"
    out.write_text("not a run")
    _refused(train_args(out), capsys, "--out", "is a file")
    assert out.read_text() == "not a run"


def test_a_failed_fresh_run_leaves_an_existing_run_intact(ppo_run, capsys):
    """``--max-steps 0 --out good_run`` used to delete good_run's checkpoints and curves."""
    out, _ = ppo_run
    before = _snapshot(out)
    _refused([*train_args(out), "--max-steps", "0"], capsys, "--max-steps")
    _refused([*train_args(out), "--max-steps", "0", "--overwrite"], capsys, "--max-steps")
    assert _snapshot(out) == before


def test_a_fresh_run_refuses_an_existing_run_without_overwrite(ppo_run, tmp_path, capsys):
    out, _ = ppo_run
    before = _snapshot(out)
    _refused(train_args(out), capsys, "--out", "--overwrite")
    assert _snapshot(out) == before
    other = tmp_path / "someone_elses"
    other.mkdir()
    (other / "data.txt").write_text("keep")
    _refused([*train_args(other), "--overwrite"], capsys, "not a training run directory")
    assert (other / "data.txt").read_text() == "keep"


@pytest.mark.parametrize("timesteps", ["512", "1024"])
def test_resume_of_a_finished_run_needs_a_larger_target(ppo_run, capsys, timesteps):
    """A finished run resumed with --timesteps ≤ its count would replace its final model with
    an older checkpoint."""
    out, _ = ppo_run
    before = _snapshot(out)
    _refused(
        ["--resume", str(out), "--timesteps", timesteps, "--no-progress"], capsys, "--timesteps"
    )
    assert _snapshot(out) == before


@pytest.mark.parametrize(
    "flags, needle",
    [
        (["--task", "bearing"], "--task"),
        (["--algo", "sac"], "--algo"),
        (["--n-envs", "4"], "--n-envs"),
        (["--out", "elsewhere"], "--out"),
        (["--conditions", "none"], "--conditions"),
        (["--mode", "pure"], "--mode"),
        (["--centralised"], "--centralised"),
        (["--hp", "gamma=0.5"], "--hp"),
        (["--max-steps", "30"], "--max-steps"),
        (["--overwrite"], "--overwrite"),
    ],
)
def test_resume_refuses_flags_that_contradict_the_saved_run(ppo_run, capsys, flags, needle):
    out, _ = ppo_run
    before = _snapshot(out)
    argv = ["--resume", str(out), "--timesteps", "2048", "--no-progress", *flags]
    _refused(argv, capsys, needle)
    assert _snapshot(out) == before


def test_resume_accepts_flags_equal_to_the_saved_run(ppo_run):
    from formation_rl.cli import resume_config

    out, info = ppo_run
    args = parse_args(["--resume", str(out), "--task", "displacement", "--n-envs", "2"])
    assert resume_config(args).task == "displacement"


def test_resume_without_checkpoint_is_a_clear_error(tmp_path, tiny_train, capsys):
    out = tmp_path / "early"
    tiny_train(out, "--stop-after", "10", timesteps=4096)
    before = _snapshot(out)
    _refused(["--resume", str(out), "--no-progress", "--no-eval"], capsys, "no complete checkpoint")
    assert _snapshot(out) == before


def _copy(run: Path, tmp_path: Path) -> tuple[Path, Path]:
    from formation_rl.runs import latest_checkpoint

    out = tmp_path / "copy"
    shutil.copytree(run, out)
    return out, latest_checkpoint(out)


@pytest.mark.parametrize(
    "damage, needle",
    [
        (lambda c: (c / "state.json").write_text("{not json"), "state.json"),
        (lambda c: (c / "state.json").write_text('{"num_timesteps": 512}'), "state.json"),
        (lambda c: (c / "model.pt").write_bytes(b"PK\x03\x04 truncated"), "model.pt"),
        (lambda c: (c / "model.pt").unlink(), "model.pt"),
        (lambda c: (c / "vecnormalize.json").write_bytes(b"\x80\x04garbage"), "vecnormalize.json"),
    ],
)
def test_resume_from_a_corrupt_checkpoint_is_a_clear_error(
    ppo_run, tmp_path, capsys, damage, needle
):
    out, ckpt = _copy(ppo_run[0], tmp_path)
    damage(ckpt)
    before = _snapshot(out)
    _refused(["--resume", str(out), "--timesteps", "2048", "--no-progress"], capsys, needle)
    assert _snapshot(out) == before


def test_corrupt_run_json_is_a_clear_error(ppo_run, tmp_path, capsys):
    out, _ = _copy(ppo_run[0], tmp_path)
    (out / "run.json").write_text("[")
    _refused(["--resume", str(out), "--no-progress"], capsys, "run.json")


def _default_out_args(seed: int = 0) -> list[str]:
    """A tiny evaluated run without --out (so into runs/<name> of the working directory)."""
    args = train_args("unused", timesteps=512, evaluate=True)
    k = args.index("--out")
    return args[:k] + args[k + 2 :] + ["--seed", str(seed)]


def test_rerunning_the_same_command_reports_the_finished_run(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    first = main(_default_out_args())
    verdict = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("verdict: ")]
    assert len(verdict) == 1
    again = main(_default_out_args())  # the README's command pasted twice: no error, no training
    second = capsys.readouterr().out
    assert "already holds this run" in second and verdict[0] in second
    assert again["num_timesteps"] == first["num_timesteps"]
    assert len(list((tmp_path / "runs").iterdir())) == 1


def test_a_different_run_in_the_default_directory_gets_a_fresh_one(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    main(_default_out_args())
    changed = _default_out_args() + ["--hp", "n_epochs=1"]  # same name, another configuration
    main(changed)
    names = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert len(names) == 2 and names[1] == names[0] + "-2"

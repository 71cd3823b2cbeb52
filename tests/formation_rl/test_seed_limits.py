"""train.py seeds: every seed in [0, 2**32) trains and resumes; anything else is
``error: --seed …`` (exit 2) before anything runs."""

from __future__ import annotations

import pytest

from formation_envs.seeding import SEED_LIMIT
from formation_rl.config import ENV_SEED_STRIDE, TrainConfig, env_seed, resume_seed

TOP = SEED_LIMIT - 1


@pytest.mark.parametrize("seed", [0, 1, 4_294_966, 4_294_967, 123_456_789, TOP])
def test_env_seeds_of_every_copy_stay_below_2_32(seed):
    base = env_seed(seed)
    assert 0 <= base and base + ENV_SEED_STRIDE - 1 < SEED_LIMIT
    if seed * ENV_SEED_STRIDE + ENV_SEED_STRIDE <= SEED_LIMIT:
        assert base == ENV_SEED_STRIDE * seed  # unchanged for every seed that fits


def test_resume_seed_stays_a_valid_seed():
    assert resume_seed(3, 1024) == 3 + 1024
    assert resume_seed(TOP, 1024) == 1023
    assert 0 <= resume_seed(TOP, 10**12) < SEED_LIMIT


@pytest.mark.parametrize("seed", [-1, SEED_LIMIT, 10**30, 1.5, True, "1", None])
def test_train_config_rejects_a_bad_seed(seed):
    with pytest.raises(ValueError, match="--seed"):
        TrainConfig(seed=seed)


@pytest.mark.parametrize("seed", [str(SEED_LIMIT), str(10**30), "-1"])
def test_train_cli_rejects_a_seed_out_of_range(tmp_path, capsys, seed):
    from formation_rl.cli import main

    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        main(["--seed", seed, "--out", str(out), "--no-progress", "--no-eval"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "error: --seed" in err and "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize(
    "centralised",
    [
        pytest.param(False, id="shared", marks=pytest.mark.slow),
        pytest.param(True, id="centralised"),
    ],
)
def test_the_largest_seed_trains_and_resumes(tmp_path, tiny_train, centralised):
    from formation_rl.cli import main

    out = tmp_path / "top"
    extra = ["--centralised"] if centralised else []
    info = tiny_train(
        out, "--seed", str(TOP), "--checkpoint-every", "512", "--stop-after", "600", *extra,
        timesteps=1024,
    )  # fmt: skip
    assert info["status"] == "running"
    info = main(["--resume", str(out), "--no-progress", "--no-eval"])
    assert info["status"] == "done" and info["num_timesteps"] == 1024

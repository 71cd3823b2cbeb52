"""scripts/convert_models.py: SB3's pickled run files to the numbers-only format."""

from __future__ import annotations

import pickle
import shutil
import warnings

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

from rl_helpers import load_script  # noqa: E402

from formation_rl import artifacts, runs  # noqa: E402
from formation_rl.policy import load_run_policy  # noqa: E402


def legacy_copy(run, dest):
    """``run`` as an older run directory: SB3's model.zip and a pickled VecNormalize only."""
    shutil.copytree(run, dest)
    policy = load_run_policy(dest)
    shutil.rmtree(dest / runs.CHECKPOINTS)
    for name in (runs.MODEL_FILE, runs.VECNORM_FILE):
        (dest / name).unlink()
    policy.model.save(dest / "model.zip")
    with open(dest / "vecnormalize.pkl", "wb") as fh:
        pickle.dump(policy.vecnorm, fh)
    return policy


def test_conversion_gives_the_same_policy_and_removes_the_pickles(ppo_run, tmp_path):
    run = tmp_path / "old"
    original = legacy_copy(ppo_run[0], run)
    with pytest.raises(ValueError, match="pickled"):
        load_run_policy(run)
    assert load_script("convert_models").main([str(run), "--observations", "4"]) == 0
    assert not any((run / n).exists() for n in runs.LEGACY_FILES)
    converted = load_run_policy(run)
    obs = np.random.default_rng(1).standard_normal((3, original.n_agents, original.obs_size))
    assert np.array_equal(converted.batch(obs), original.batch(obs))


def test_keep_pickles_and_refusals(ppo_run, tmp_path, capsys):
    run = tmp_path / "old"
    legacy_copy(ppo_run[0], run)
    script = load_script("convert_models")
    assert script.main([str(run), "--keep-pickles"]) == 0
    assert (run / "model.zip").is_file() and (run / runs.MODEL_FILE).is_file()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", artifacts.UnsafePickleWarning)
        load_run_policy(run, allow_pickle=True)
    with pytest.raises(SystemExit) as exc:
        script.main([str(tmp_path / "nothing")])
    assert exc.value.code == 2 and "not run directories" in capsys.readouterr().err
    (run / "vecnormalize.pkl").write_bytes(b"not a pickle")
    assert script.main([str(run)]) == 2
    assert "vecnormalize.pkl cannot be loaded" in capsys.readouterr().err

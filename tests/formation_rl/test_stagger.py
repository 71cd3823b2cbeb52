"""formation_rl.stagger: copies start at spread episode phases; --stagger reaches the env."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from formation_envs.sb3 import SharedPolicyVecEnv  # noqa: E402
from formation_rl.cli import build_parser, config_from_args  # noqa: E402
from formation_rl.config import TrainConfig  # noqa: E402
from formation_rl.stagger import StaggeredStarts, start_phases  # noqa: E402
from formation_rl.trainer import make_base_env  # noqa: E402


def test_phases_are_spread_over_one_episode():
    assert start_phases(4, 16).tolist() == [0, 4, 8, 12]
    assert start_phases(3, 400).tolist() == [0, 133, 266]


def test_reset_leaves_copy_c_at_its_phase_and_episodes_keep_their_length():
    venv = StaggeredStarts(SharedPolicyVecEnv("displacement", 4, seed=0, max_steps=16))
    obs = venv.reset()
    engine = venv.venv.engine
    assert engine.steps.tolist() == [0, 4, 8, 12]
    assert obs.shape == (venv.num_envs, venv.venv.layout.size)
    np.testing.assert_array_equal(obs, engine.last_obs.reshape(venv.num_envs, -1))
    n = venv.venv.n_agents
    ends = []
    for t in range(16):
        venv.step_async(np.zeros((venv.num_envs, 2), dtype=np.float32))
        _, _, dones, _ = venv.step_wait()
        ends += [(t, c) for c in np.flatnonzero(dones[::n]).tolist()]
    # copy c (at step φ_c) ends after 16 − φ_c more steps: the phases stay spread
    assert ends == [(3, 3), (7, 2), (11, 1), (15, 0)]


def test_stagger_needs_the_shared_env():
    with pytest.raises(TypeError, match="SharedPolicyVecEnv"):
        StaggeredStarts(object())
    with pytest.raises(ValueError, match="--stagger"):
        TrainConfig(stagger=True, centralised=True)


def test_staggered_by_default_and_off_with_the_flag():
    def cfg_of(*argv):
        return config_from_args(build_parser().parse_args(list(argv)))

    assert TrainConfig().stagger and cfg_of().stagger and cfg_of("--stagger").stagger
    assert not cfg_of("--no-stagger").stagger
    assert not TrainConfig(centralised=True).stagger  # one gym env per copy: nothing to spread
    assert TrainConfig.from_dict({"task": "bearing"}).stagger is False  # an old run.json
    venv = make_base_env(cfg_of("--no-stagger", "--n-envs", "2"))
    assert not isinstance(venv.venv, StaggeredStarts)
    venv.close()


def test_flag_builds_a_staggered_train_env():
    args = build_parser().parse_args(["--stagger", "--n-envs", "2", "--max-steps", "16"])
    cfg = config_from_args(args)
    assert cfg.stagger
    venv = make_base_env(cfg)
    venv.reset()
    chain = []
    v = venv
    while hasattr(v, "venv"):
        chain.append(type(v).__name__)
        v = v.venv
    assert "StaggeredStarts" in chain
    assert v.engine.steps.tolist() == [0, 8]


def test_episodes_begun_in_the_warm_up_are_reported_whole():
    cfg = config_from_args(build_parser().parse_args(["--n-envs", "4", "--max-steps", "16"]))
    venv = make_base_env(cfg)  # staggered by default
    venv.seed(0)
    venv.reset()
    n = venv.unwrapped.n_agents
    lengths, returns = [], []
    for _ in range(16):  # every copy ends exactly once: its phase is < 16
        venv.step_async(np.zeros((venv.num_envs, 2), dtype=np.float32))
        _, rewards, _, infos = venv.step_wait()
        for k in range(0, venv.num_envs, n):
            if "episode" in infos[k]:
                lengths.append(infos[k]["episode"]["l"])
                returns.append(infos[k]["episode"]["r"])
    assert lengths == [16] * 4
    assert all(r < 0 for r in returns)
    venv.close()

"""Seeds: one rule (formation_envs.seeding) for every form — Python or numpy integers in
[0, 2**32), anything else a ConfigError naming the seed; batched copies wrap mod 2**32."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import formation_envs  # noqa: F401  (registers the gymnasium ids)
from baselines.evaluate import main as evaluate_main
from baselines.passivity import PassivityController
from baselines.rollout import rollout
from formation_envs import distance_v0
from formation_envs.errors import ConfigError
from formation_envs.gym_env import FormationGymEnv
from formation_envs.seeding import SEED_LIMIT, check_seed, copy_seed
from formation_envs.vector import FormationVectorEnv

TOP = SEED_LIMIT - 1
BAD = [True, np.bool_(False), 1.5, np.float64(2.0), "3", [1, 2], -1, np.int64(-1), SEED_LIMIT,
       10**30, np.uint64(2**63)]  # fmt: skip
GOOD = [0, 3, np.int64(3), np.uint32(3), np.int8(3), TOP, np.uint64(TOP)]


def _shared_policy(seed):
    from formation_envs.sb3 import SharedPolicyVecEnv

    return SharedPolicyVecEnv("distance", 2, seed=seed)


def _torchrl(seed):
    pytest.importorskip("torchrl")
    from formation_envs.torchrl import TorchRLFormationEnv

    return TorchRLFormationEnv("distance", 2, seed=seed)


#: Every place a user gives a seed: a callable taking the seed.
SEEDED = {
    "parallel.reset": lambda s: distance_v0.parallel_env().reset(seed=s),
    "gym.reset": lambda s: gym.make("formation_envs/Distance-v0").reset(seed=s),
    "vector(seed=)": lambda s: FormationVectorEnv("distance", 2, seed=s),
    "vector.reset": lambda s: FormationVectorEnv("distance", 2).reset(seed=s),
    "shared_policy(seed=)": _shared_policy,
    "shared_policy.seed": lambda s: _shared_policy(None).seed(s),
    "torchrl(seed=)": _torchrl,
    "torchrl.set_seed": lambda s: _torchrl(None).set_seed(s),
}


@pytest.mark.parametrize("seed", GOOD, ids=repr)
def test_check_seed_accepts_python_and_numpy_integers_in_range(seed):
    out = check_seed(seed)
    assert type(out) is int and out == int(seed)


@pytest.mark.parametrize("seed", BAD, ids=repr)
def test_check_seed_rejects_everything_else_naming_the_argument(seed):
    with pytest.raises(ConfigError, match=r"my_seed must be an integer in \[0, 2\*\*32\)"):
        check_seed(seed, "my_seed")


def test_check_seed_takes_none_unless_required():
    assert check_seed(None) is None
    with pytest.raises(ConfigError, match="--seed"):
        check_seed(None, "--seed", optional=False)


@pytest.mark.parametrize("where", SEEDED)
@pytest.mark.parametrize("seed", [-1, 1.5, "abc", True, SEED_LIMIT, 10**30], ids=repr)
def test_every_form_rejects_a_bad_seed_as_a_config_error(where, seed):
    with pytest.raises(ConfigError, match="seed"):
        SEEDED[where](seed)


@pytest.mark.parametrize("where", SEEDED)
@pytest.mark.parametrize("seed", [np.int64(3), np.uint32(7), TOP], ids=repr)
def test_every_form_accepts_numpy_integers_and_the_largest_seed(where, seed):
    SEEDED[where](seed)


def test_a_numpy_seed_gives_the_int_seeds_episode():
    for make in (lambda: distance_v0.parallel_env(), lambda: FormationGymEnv("distance")):
        a, _ = make().reset(seed=np.int64(5))
        b, _ = make().reset(seed=5)
        np.testing.assert_array_equal(
            np.concatenate(list(a.values())) if isinstance(a, dict) else a,
            np.concatenate(list(b.values())) if isinstance(b, dict) else b,
        )


def test_vector_copy_seeds_wrap_around_mod_2_32():
    """Copy c of a vector env seeded s equals the single env reset with (s + c) mod 2**32."""
    assert copy_seed(TOP, 1) == 0 and copy_seed(5, 2) == 7
    venv = FormationVectorEnv("distance", 3, seed=TOP - 1)
    obs, _ = venv.reset()
    for c, s in enumerate([TOP - 1, TOP, 0]):
        single, _ = FormationGymEnv("distance").reset(seed=s)
        np.testing.assert_array_equal(obs[c], single)


def test_a_list_of_seeds_is_checked_per_copy():
    venv = FormationVectorEnv("distance", 2)
    venv.reset(seed=[1, np.int64(2)])
    with pytest.raises(ConfigError, match=r"seed\[1\]"):
        venv.reset(seed=[1, -1])
    with pytest.raises(ConfigError, match="one per copy"):
        venv.reset(seed=[1])


def test_rollout_seeds_are_checked():
    env = distance_v0.parallel_env()
    with pytest.raises(ConfigError, match="seed"):
        rollout(env, PassivityController(env), seeds=[0, -1])


@pytest.mark.parametrize(
    "argv",
    [["--seed", "-1"], ["--seed", str(SEED_LIMIT)], ["--seed", str(TOP), "--episodes", "2"]],
)
def test_evaluate_cli_rejects_a_seed_out_of_range(capsys, argv):
    with pytest.raises(SystemExit) as exc:
        evaluate_main(["--task", "distance", *argv, "--no-progress"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "error: --seed" in err and "Traceback" not in err

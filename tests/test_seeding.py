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


# ------------------------------------------------------------------ the counter-based stream


def _stream(keys, counters, m):
    from formation_envs.seeding import stream_normals

    out = np.empty((len(keys), m))
    stream_normals(np.asarray(keys, dtype=np.uint64), np.asarray(counters, dtype=np.int64), out)
    return out


def test_stream_normals_have_standard_normal_statistics():
    """400,000 draws over 100 keys × 400 steps: mean 0, variance 1, no correlation between
    neighbours in a row or between steps, and a normal distribution (KS test)."""
    from scipy import stats

    keys = np.random.default_rng(3).integers(0, 2**64, size=100, dtype=np.uint64)
    rows = [_stream(keys, np.full(100, t), 10) for t in range(400)]
    z = np.stack(rows)  # (T, K, m)
    flat = z.ravel()
    assert abs(flat.mean()) < 5 / np.sqrt(flat.size)
    assert abs(flat.var() - 1.0) < 5 * np.sqrt(2 / flat.size)
    bound = 5 / np.sqrt(flat.size / 10)
    assert abs(np.corrcoef(z[..., 0].ravel(), z[..., 1].ravel())[0, 1]) < bound  # cos/sin pair
    assert abs(np.corrcoef(z[..., 1].ravel(), z[..., 2].ravel())[0, 1]) < bound  # next pair
    assert abs(np.corrcoef(z[:-1].ravel(), z[1:].ravel())[0, 1]) < 5 / np.sqrt(flat.size)
    assert abs(np.corrcoef(z[:, :-1].ravel(), z[:, 1:].ravel())[0, 1]) < 5 / np.sqrt(flat.size)
    assert stats.kstest(flat, "norm").pvalue > 1e-4
    assert np.isfinite(flat).all()


def test_stream_normals_are_a_function_of_key_and_step():
    """The same (key, step) gives the same row in any batch and any order; another key or
    step gives other numbers; an odd row length is the even one's prefix."""
    keys, steps = [7, 2**63 + 5, 7], [3, 3, 4]
    a = _stream(keys, steps, 5)
    assert np.array_equal(a, _stream(keys[::-1], steps[::-1], 5)[::-1])
    assert np.array_equal(a[1], _stream([keys[1]], [3], 5)[0])
    assert not np.isin(a[0], a[1]).any() and not np.isin(a[0], a[2]).any()
    assert np.array_equal(_stream([7], [3], 6)[0, :5], a[0])


def test_stream_key_comes_from_the_copys_generator():
    from formation_envs.seeding import stream_key

    assert stream_key(np.random.default_rng(9)) == stream_key(np.random.default_rng(9))
    assert stream_key(np.random.default_rng(9)) != stream_key(np.random.default_rng(10))


_M64 = (1 << 64) - 1


def _splitmix64_reference(seed: int, count: int) -> list[int]:
    """SplitMix64 in plain Python integers, as Vigna's splitmix64.c: state += γ, then the
    finaliser of the state."""
    out, state = [], seed
    for _ in range(count):
        state = (state + 0x9E3779B97F4A7C15) & _M64
        z = state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
        out.append(z ^ (z >> 31))
    return out


def test_splitmix64_is_the_published_generator():
    """The Python reference gives the published first outputs of seed 1234567 (Rosetta Code,
    "Pseudo-random numbers/Splitmix64"), and the kernel's output n of a key is the reference's
    output n of that seed, for keys across the 64-bit range."""
    from formation_envs.seeding import _splitmix

    published = [6457827717110365317, 3203168211198807973, 9817491932198370423,
                 4593380528125082431, 16408922859458223821]  # fmt: skip
    assert _splitmix64_reference(1234567, 5) == published
    for key in (0, 1234567, 2**63 + 11, _M64):
        want = _splitmix64_reference(key, 40)
        got = [int(_splitmix(np.uint64(key), np.uint64(n))) for n in range(40)]
        assert got == want


def test_stream_normals_are_box_muller_of_the_splitmix64_outputs():
    """Row (key, t) of m normals: pair p uses outputs 2P·t + 2p and 2P·t + 2p + 1 of the
    key's SplitMix64 (P = ⌈m/2⌉), mapped to u = (⌊x / 2¹¹⌋ + ½)·2⁻⁵³ and through Box–Muller;
    recomputed here in plain Python floats (math)."""
    import math

    key, m = 2**61 + 12345, 7
    pairs = (m + 1) // 2
    for t in (0, 1, 5, 1000):
        x = _splitmix64_reference(key, 2 * pairs * (t + 1))[2 * pairs * t :]
        u = [((v >> 11) + 0.5) / 2.0**53 for v in x]
        want = []
        for p in range(pairs):
            r = math.sqrt(-2.0 * math.log(u[2 * p]))
            want += [r * math.cos(2.0 * math.pi * u[2 * p + 1]),
                     r * math.sin(2.0 * math.pi * u[2 * p + 1])]  # fmt: skip
        np.testing.assert_allclose(_stream([key], [t], m)[0], want[:m], rtol=1e-13, atol=1e-15)

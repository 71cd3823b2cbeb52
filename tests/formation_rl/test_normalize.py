"""formation_rl.normalize: FastVecNormalize gives SB3's VecNormalize numbers bit for bit and
saves SB3's own class."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
from gymnasium import spaces

sb3 = pytest.importorskip("stable_baselines3")

from stable_baselines3.common.running_mean_std import RunningMeanStd  # noqa: E402
from stable_baselines3.common.vec_env import VecNormalize  # noqa: E402

from formation_rl import trainer  # noqa: E402
from formation_rl.config import TrainConfig  # noqa: E402
from formation_rl.normalize import FastVecNormalize, update_moments  # noqa: E402


def _config(**kw) -> TrainConfig:
    """3 copies with 12-step episodes: several time-limit ends (terminal observations)."""
    return TrainConfig(**{"task": "distance", "n_envs": 3, "env_kwargs": {"max_steps": 12}, **kw})


def _pair(cfg: TrainConfig, **kw) -> tuple[VecNormalize, FastVecNormalize]:
    """SB3's and the fast wrapper around two identically seeded train envs, after reset."""
    envs = []
    for cls in (VecNormalize, FastVecNormalize):
        venv = cls(trainer.make_base_env(cfg), gamma=0.99, **kw)
        trainer.seed_envs(venv, cfg, 0)
        envs.append(venv)
    for venv in envs:
        venv.reset()
    return envs[0], envs[1]


def _same_array(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)


def _same(a, b) -> bool:
    """The same value: arrays by dtype, shape and entries, dicts key by key (an episode's wall
    time "t" aside), anything else by ==."""
    if isinstance(a, dict):
        keys = a.keys() - {"t"} if "r" in a and "l" in a else a.keys()
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in keys)
    if isinstance(a, np.ndarray):
        return _same_array(a, b)
    return type(a) is type(b) and a == b


def _assert_same_state(ref: VecNormalize, fast: VecNormalize, returns: bool = True) -> None:
    """The same statistics and last raw step (``returns``: and discounted returns R, which
    are not saved)."""
    for name in ("obs_rms", "ret_rms") if ref.norm_obs else ("ret_rms",):
        r, f = getattr(ref, name), getattr(fast, name)
        assert _same_array(r.mean, f.mean) and _same_array(r.var, f.var), name
        assert r.count == f.count, name
    assert not returns or _same_array(ref.returns, fast.returns)
    assert _same_array(ref.old_obs, fast.old_obs) and _same_array(ref.old_reward, fast.old_reward)


def _step_both(ref: VecNormalize, fast: VecNormalize, steps: int, seed: int = 0) -> int:
    """Step both with the same random unit actions; compare everything; the number of
    terminal observations seen."""
    rng = np.random.default_rng(seed)
    terminals = 0
    for _ in range(steps):
        a = rng.uniform(-1, 1, size=(ref.num_envs, *ref.action_space.shape)).astype(np.float32)
        out_r, out_f = ref.step(a), fast.step(a)
        for x, y in zip(out_r[:3], out_f[:3], strict=True):  # obs, rewards, dones
            assert _same_array(x, y)
        assert all(_same(x, y) for x, y in zip(out_r[3], out_f[3], strict=True))
        terminals += sum("terminal_observation" in i for i in out_f[3])
        _assert_same_state(ref, fast)
    return terminals


@pytest.mark.parametrize(
    "kw",
    [
        {},  # train.py's route: shared env, staggered starts, "hard" conditions
        {"augment": True},  # terminal observations rewritten by the action wrapper
        {"centralised": True},  # DummyVecEnv + VecMonitor of the gymnasium view
    ],
)
def test_a_rollout_is_sb3s_bit_for_bit(kw):
    ref, fast = _pair(_config(**kw))
    assert _step_both(ref, fast, 40) > 0  # episodes ended: terminal observations normalised
    ref.training = fast.training = False  # evaluation: statistics frozen
    _step_both(ref, fast, 14, seed=1)
    obs = np.random.default_rng(2).normal(size=(7, ref.observation_space.shape[0]))  # float64
    assert _same_array(ref.normalize_obs(obs), fast.normalize_obs(obs))


@pytest.mark.parametrize(
    "kw",
    [
        {"clip_obs": 0.5, "clip_reward": 0.5},  # both clips active
        {"norm_obs": False},  # SB3's own path: no observation statistics
    ],
)
def test_other_settings_are_sb3s_bit_for_bit(kw):
    ref, fast = _pair(_config(), **kw)
    _step_both(ref, fast, 26)
    if ref.norm_obs:  # the clip was reached
        assert np.abs(ref.normalize_obs(ref.old_obs)).max() == 0.5


def test_update_moments_is_running_mean_stds_update():
    rng = np.random.default_rng(0)
    cases = [((128, 56), np.float32, 3), ((128,), np.float64, 3), ((9, 3), np.float16, 1)]
    for shape, dtype, decades in cases:  # float16: SB3's own update (np.mean sums in float32)
        ref, mine = RunningMeanStd(shape=shape[1:]), RunningMeanStd(shape=shape[1:])
        for _ in range(20):
            scale, shift = 10 ** rng.uniform(-decades, decades, size=2)
            arr = (rng.normal(size=shape) * scale + shift).astype(dtype)
            ref.update(arr)
            update_moments(mine, arr)
            assert _same_array(ref.mean, mine.mean) and _same_array(ref.var, mine.var)
            assert ref.count == mine.count


def test_a_saved_fast_wrapper_is_a_plain_vecnormalize_file(tmp_path):
    ref, fast = _pair(_config())
    _step_both(ref, fast, 20)
    fast.save(tmp_path / "vn.pkl")
    data = (tmp_path / "vn.pkl").read_bytes()
    assert b"formation_rl" not in data and b"FastVecNormalize" not in data
    plain = VecNormalize.load(tmp_path / "vn.pkl", trainer.make_base_env(_config()))
    assert type(plain) is VecNormalize
    _assert_same_state(fast, plain, returns=False)
    assert type(pickle.loads(pickle.dumps(fast))) is VecNormalize
    assert type(copy.deepcopy(fast)) is VecNormalize
    assert type(fast) is FastVecNormalize  # pickling left the original alone


def test_load_resumes_as_the_fast_wrapper_with_sb3s_numbers(tmp_path):
    # a run resumed from a checkpoint: either class's file, continued either way, the same
    cfg = _config()
    ref, fast = _pair(cfg)
    _step_both(ref, fast, 20)
    ref.save(tmp_path / "ref.pkl")
    fast.save(tmp_path / "fast.pkl")
    for path in ("ref.pkl", "fast.pkl"):
        r = VecNormalize.load(tmp_path / path, trainer.make_base_env(cfg))
        f = FastVecNormalize.load(tmp_path / path, trainer.make_base_env(cfg))
        assert type(r) is VecNormalize and type(f) is FastVecNormalize
        _assert_same_state(ref, f, returns=False)
        for venv in (r, f):
            trainer.seed_envs(venv, cfg, 7)
        assert _same_array(r.reset(), f.reset())
        _step_both(r, f, 30, seed=3)


@pytest.mark.parametrize("backend", ["auto", "numpy"])
def test_float32_batches_of_every_size_are_numpys(backend, monkeypatch):
    """The compiled moments and normalisation (formation_rl.normalize_numba, with numba) and
    the numpy path ($FORMATION_ENVS_BACKEND=numpy) both give np.mean/np.var and SB3's
    normalisation bit for bit: batches of 1 to 1000 rows (counts that are not powers of two
    round the division), values over 6 decades, both clips reached, a NaN kept."""
    monkeypatch.setenv("FORMATION_ENVS_BACKEND", backend)
    rng = np.random.default_rng(5)
    for n, k in [(1, 4), (3, 56), (7, 9), (100, 56), (128, 56), (129, 3), (1000, 17)]:
        ref, mine = RunningMeanStd(shape=(k,)), RunningMeanStd(shape=(k,))
        for _ in range(3):
            arr = (rng.normal(size=(n, k)) * 10 ** rng.uniform(-3, 3, size=k)).astype(np.float32)
            ref.update(arr)
            update_moments(mine, arr)
            assert _same_array(ref.mean, mine.mean) and _same_array(ref.var, mine.var)
        ref_r, mine_r = RunningMeanStd(shape=()), RunningMeanStd(shape=())
        for _ in range(3):  # the returns: a float64 vector, numpy's pairwise sums
            ret = rng.normal(size=n) * 10 ** rng.uniform(-3, 3) + rng.normal()
            ref_r.update(ret)
            update_moments(mine_r, ret)
            assert type(ref_r.mean) is type(mine_r.mean) and ref_r.mean == mine_r.mean
            assert type(ref_r.var) is type(mine_r.var) and ref_r.var == mine_r.var
        sb3_env = VecNormalize.__new__(VecNormalize)
        fast_env = FastVecNormalize.__new__(FastVecNormalize)
        for env in (sb3_env, fast_env):
            env.obs_rms, env.epsilon, env.clip_obs, env.norm_obs = ref, 1e-8, 2.0, True
            env.observation_space = spaces.Box(-np.inf, np.inf, (k,), np.float32)
        obs = (3 * rng.normal(size=(n, k))).astype(np.float32) * np.float32(
            10 ** rng.uniform(-2, 2)
        )
        obs[0, 0] = np.nan
        want, got = sb3_env.normalize_obs(obs), fast_env.normalize_obs(obs)
        assert got.dtype == want.dtype == np.float32 and got.tobytes() == want.tobytes()
        assert np.isnan(got[0, 0])

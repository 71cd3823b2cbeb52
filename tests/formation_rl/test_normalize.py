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
from stable_baselines3.common.vec_env import VecEnv, VecNormalize  # noqa: E402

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
        for row in (obs[0], obs[-1].copy()):  # one (terminal) observation (k,), then a copy
            want, got = sb3_env.normalize_obs(row), fast_env.normalize_obs(row)
            assert got.shape == want.shape and got.tobytes() == want.tobytes()
            assert got.flags.owndata


# ------------------------------------------------- the compiled training step (normalize_numba)
class _Replay(VecEnv):
    """A VecEnv replaying given steps (o, r, dones); a done copy's info carries a terminal
    observation (its row reversed)."""

    def __init__(self, obs0: np.ndarray, steps: list[tuple[np.ndarray, np.ndarray, np.ndarray]]):
        space = spaces.Box(-np.inf, np.inf, obs0.shape[1:], obs0.dtype)
        super().__init__(obs0.shape[0], space, spaces.Box(-1, 1, (2,), np.float32))
        self._obs0, self._steps, self._t = obs0, steps, 0

    def reset(self):
        self._t = 0
        return self._obs0.copy()

    def step_async(self, actions):
        pass

    def step_wait(self):
        obs, rewards, dones = (a.copy() for a in self._steps[self._t])
        self._t += 1
        infos = [
            {"terminal_observation": o[::-1].copy()} if d else {}
            for o, d in zip(obs, dones, strict=True)
        ]
        return obs, rewards, dones, infos

    def close(self):
        pass

    def get_attr(self, attr_name, indices=None):
        return [None] * self.num_envs

    def set_attr(self, attr_name, value, indices=None):
        pass

    def env_method(self, method_name, *args, indices=None, **kwargs):
        return [None] * self.num_envs

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * self.num_envs


def _replay(case: str, steps: int = 30) -> tuple[np.ndarray, list]:
    """The first observation and the steps of a ``case``: n copies of k values over 6
    decades, rewards over 4, ~20% of the copies done each step; "nan"/"inf" put NaN/±inf in
    some observations and rewards, "batch1" has one copy, "float64" float64 observations."""
    rng = np.random.default_rng(len(case))
    n, k = (1, 5) if case == "batch1" else (13, 5)  # 13: v·n and δ·n round
    dtype = np.float64 if case == "float64" else np.float32
    scale = 10 ** rng.uniform(-3, 3, size=k)

    def draw_obs():
        return (rng.normal(size=(n, k)) * scale + rng.normal(size=k)).astype(dtype)

    out = []
    for t in range(steps):
        obs, rewards = draw_obs(), rng.normal(size=n) * 10 ** rng.uniform(-2, 2) - 0.3
        if case == "nan" and t in (4, 9):  # a NaN observation value, then a NaN reward
            obs[0, t % k] = np.nan
            rewards[-1] = np.nan if t == 9 else rewards[-1]
        if case == "inf" and t in (4, 9):
            obs[-1, 1] = np.inf if t == 4 else -np.inf
            rewards[0] = -np.inf if t == 9 else rewards[0]
        out.append((obs, rewards, rng.random(n) < 0.2))
    return draw_obs(), out


def _same_bits(a, b) -> bool:
    """The same type, dtype, shape and bytes (NaNs by their bits, ±0 apart)."""
    x, y = np.asarray(a), np.asarray(b)
    return (
        type(a) is type(b)
        and x.dtype == y.dtype
        and x.shape == y.shape
        and x.tobytes() == y.tobytes()
    )


def _assert_same_bits(ref: VecNormalize, fast: VecNormalize) -> None:
    """SB3's statistics and R bit for bit, and of the same types (count a float)."""
    for name in ("obs_rms", "ret_rms"):
        r, f = getattr(ref, name), getattr(fast, name)
        assert _same_bits(r.mean, f.mean) and _same_bits(r.var, f.var), name
        assert type(r.count) is type(f.count) and r.count == f.count, name
    assert _same_bits(ref.returns, fast.returns)


@pytest.mark.parametrize("backend", ["auto", "numpy"])
@pytest.mark.parametrize("case", ["plain", "clip", "nan", "inf", "batch1", "float64", "raw_r"])
def test_compiled_steps_are_sb3s_bit_for_bit(case, backend, monkeypatch):
    """Steps in a row through SB3's VecNormalize and the fast one, replayed: the same õ, r̃,
    statistics and R (reset where done) bit for bit, with numba the float32 steps in the
    compiled calls and the float64 observations in numpy's ($FORMATION_ENVS_BACKEND=numpy:
    all numpy). "clip": both clips reached; "raw_r": norm_reward=False; terminal
    observations (k,) normalised, compiled as a batch of 1."""
    from formation_envs.core import numba_chosen

    monkeypatch.setenv("FORMATION_ENVS_BACKEND", backend)
    calls = []
    if numba_chosen():
        from formation_rl import normalize_numba

        def spy(*args, _train_step=normalize_numba.train_step):
            calls.append(args[0].shape)
            return _train_step(*args)

        monkeypatch.setattr(normalize_numba, "train_step", spy)
    kw = {"clip_obs": 0.5, "clip_reward": 0.5} if case == "clip" else {}
    kw |= {"norm_reward": False} if case == "raw_r" else {}
    obs0, steps = _replay(case)
    ref = VecNormalize(_Replay(obs0, steps), gamma=0.9, **kw)
    fast = FastVecNormalize(_Replay(obs0, steps), gamma=0.9, **kw)
    with np.errstate(all="ignore"):
        assert _same_bits(ref.reset(), fast.reset())
        outs = []
        for _ in steps:
            ref.step_async(None)
            fast.step_async(None)
            out_r, out_f = ref.step_wait(), fast.step_wait()
            for x, y in zip(out_r[:3], out_f[:3], strict=True):
                assert _same_bits(x, y)
            for x, y in zip(out_r[3], out_f[3], strict=True):
                assert x.keys() == y.keys()
                assert all(_same_bits(x[key], y[key]) for key in x)
            _assert_same_bits(ref, fast)
            assert np.all(fast.returns[out_f[2]] == 0)
            outs.append(out_f)
    compiled = numba_chosen() and case != "float64"  # float64 observations: numpy's step
    assert len(calls) == (len(steps) if compiled else 0)
    assert sum(o[2].sum() for o in outs) > 0  # copies were done: R reset, terminal õ
    obs, rewards = np.stack([o[0] for o in outs]), np.stack([o[1] for o in outs])
    if case == "clip":
        assert np.abs(obs).max() == 0.5 and np.abs(rewards).max() == 0.5
    if case in ("nan", "inf"):  # carried into the statistics, as SB3's
        assert np.isnan(obs).any() and np.isnan(rewards).any()


def test_the_update_assigns_new_statistics_as_sb3s():
    """SB3's update_from_moments assigns new μ, σ² (R's: float64 scalars): the arrays held
    from before a step keep their values, with the compiled step too."""
    obs0, steps = _replay("plain", 3)
    for cls in (VecNormalize, FastVecNormalize):
        venv = cls(_Replay(obs0, steps))
        venv.reset()
        venv.step_async(None)
        venv.step_wait()
        held = [venv.obs_rms.mean, venv.obs_rms.var]
        copies = [a.copy() for a in held]
        venv.step_async(None)
        venv.step_wait()
        assert venv.obs_rms.mean is not held[0] and venv.obs_rms.var is not held[1]
        assert all(_same_bits(a, b) for a, b in zip(held, copies, strict=True))
        assert type(venv.ret_rms.mean) is type(venv.ret_rms.var) is np.float64
        assert type(venv.obs_rms.count) is float  # reset and 2 steps of 13: c ← n + c
        assert venv.obs_rms.count == 13 + (13 + (13 + 1e-4))


@pytest.mark.parametrize("backend", ["auto", "numpy"])
def test_a_zero_scale_divides_as_numpy(backend, monkeypatch):
    """ε = 0 and σ² = 0: (o − μ) / 0 is ±inf (clipped) or NaN, as numpy's, in the compiled
    normalisation too (numpy's error model, no ZeroDivisionError)."""
    monkeypatch.setenv("FORMATION_ENVS_BACKEND", backend)
    rms = RunningMeanStd(shape=(3,))
    rms.var[:] = [0.0, 1.0, 0.0]
    sb3_env = VecNormalize.__new__(VecNormalize)
    fast_env = FastVecNormalize.__new__(FastVecNormalize)
    for env in (sb3_env, fast_env):
        env.obs_rms, env.epsilon, env.clip_obs, env.norm_obs = rms, 0.0, 5.0, True
        env.observation_space = spaces.Box(-np.inf, np.inf, (3,), np.float32)
    obs = np.array([[1, 2, 0], [-1, 0, 0]], np.float32)
    with np.errstate(all="ignore"):
        want, got = sb3_env.normalize_obs(obs), fast_env.normalize_obs(obs)
    assert got.tobytes() == want.tobytes() and np.isnan(got[:, 2]).all()
    assert got[0, 0] == 5 and got[1, 0] == -5

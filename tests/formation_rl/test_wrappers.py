"""formation_rl.wrappers: residual / pure actions on the PettingZoo, gymnasium and VecEnv forms."""

from __future__ import annotations

import importlib

import gymnasium as gym
import numpy as np
import pytest

import formation_envs
from baselines import PassivityController
from formation_envs.sb3 import SharedPolicyVecEnv
from formation_rl.wrappers import ResidualGymWrapper, ResidualParallelEnv, ResidualVecEnv

TASK_NAMES = sorted(formation_envs.TASKS)
GYM_ID = {task: gid for gid, task in formation_envs.GYM_IDS.items()}
CONDITIONS = [None, "hard"]
STEPS = 40
SEED = 5


def _pz(task: str, conditions: str | None, **kw):
    module = importlib.import_module(formation_envs.TASK_MODULES[task])
    if conditions is not None:
        kw["conditions"] = conditions
    return module.parallel_env(**kw)


def _kw(conditions: str | None) -> dict:
    return {} if conditions is None else {"conditions": conditions}


def _baseline_run(task, conditions, seed, steps=STEPS):
    """Observations and positions of the clipped baseline on the plain PettingZoo env."""
    env = _pz(task, conditions)
    ctrl = PassivityController(env, saturate=True)
    obs, _ = env.reset(seed=seed)
    out_obs, out_q = [], []
    for _ in range(steps):
        out_obs.append(np.stack([obs[a] for a in env.possible_agents]))
        obs, *_ = env.step(ctrl(obs))
        out_q.append(env.unwrapped.positions)
        if not env.agents:
            break
    return out_obs, out_q


@pytest.mark.parametrize("conditions", CONDITIONS)
@pytest.mark.parametrize("task", TASK_NAMES)
def test_zero_residual_is_the_baseline_pettingzoo(task, conditions):
    ref_obs, ref_q = _baseline_run(task, conditions, SEED)
    env = ResidualParallelEnv(_pz(task, conditions), augment=True)
    d = env.unwrapped.config.dim
    obs, _ = env.reset(seed=SEED)
    ctrl = PassivityController(env.unwrapped, saturate=True)
    for k in range(len(ref_q)):
        stacked = np.stack([obs[a] for a in env.possible_agents])
        np.testing.assert_array_equal(stacked[:, :-d], ref_obs[k])
        # the appended entries are the baseline's force for each agent
        raw = {a: stacked[i, :-d] for i, a in enumerate(env.possible_agents)}
        np.testing.assert_allclose(
            stacked[:, -d:], np.stack(list(ctrl(raw).values())), rtol=1e-6, atol=1e-6
        )
        obs, *_ = env.step({a: np.zeros(d, np.float32) for a in env.agents})
        np.testing.assert_array_equal(env.unwrapped.positions, ref_q[k])


@pytest.mark.parametrize("conditions", CONDITIONS)
@pytest.mark.parametrize("task", TASK_NAMES)
def test_zero_residual_is_the_baseline_gym(task, conditions):
    ref_obs, ref_q = _baseline_run(task, conditions, SEED)
    env = ResidualGymWrapper(gym.make(GYM_ID[task], **_kw(conditions)))
    n, d = env.n_agents, env.dim
    assert env.action_space.shape == (n * d,)
    assert env.action_space.low.min() == -1 and env.action_space.high.max() == 1
    obs, _ = env.reset(seed=SEED)
    for k in range(len(ref_q)):
        np.testing.assert_array_equal(obs, ref_obs[k].reshape(-1))
        obs, *_ = env.step(np.zeros(n * d, np.float32))
        np.testing.assert_array_equal(env.unwrapped.positions, ref_q[k])


@pytest.mark.parametrize("conditions", CONDITIONS)
@pytest.mark.parametrize("task", TASK_NAMES)
def test_zero_residual_is_the_baseline_vecenv(task, conditions):
    copies = 3
    venv = ResidualVecEnv(SharedPolicyVecEnv(task, copies, seed=SEED, **_kw(conditions)))
    refs = [_baseline_run(task, conditions, SEED + c) for c in range(copies)]
    n, d = venv.n_agents, venv.dim
    obs = venv.reset()
    steps = min(len(r[1]) for r in refs)
    for k in range(steps):
        for c in range(copies):
            np.testing.assert_array_equal(obs[c * n : (c + 1) * n], refs[c][0][k])
        obs, *_ = venv.step(np.zeros((copies * n, d), np.float32))
        q = venv.unwrapped.positions
        for c in range(copies):
            np.testing.assert_array_equal(q[c], refs[c][1][k])


@pytest.mark.parametrize("mode", ["residual", "pure"])
def test_applied_force_is_the_documented_map(mode, rng):
    """u = clip(u^base + σ a, ±ū) (residual) or σ_pure a (pure), in every form."""
    env = ResidualParallelEnv(_pz("angle", "hard"), mode=mode)
    amap = env.action_map
    cfg = env.unwrapped.config
    assert amap.bound == cfg.max_force == 2.0  # the hard condition's actuator limit
    assert amap.scale == (1.0 if mode == "residual" else 2.0)
    ctrl = PassivityController(env.unwrapped, saturate=True)
    obs, _ = env.reset(seed=1)
    for _ in range(10):
        a = rng.uniform(-1, 1, size=(4, 2)).astype(np.float32)
        base = np.stack(list(ctrl(obs).values())).astype(float)
        expect = np.clip(base + a, -2, 2) if mode == "residual" else 2.0 * a.astype(float)
        obs, *_ = env.step({f"agent_{i}": a[i] for i in range(4)})
        np.testing.assert_allclose(env.unwrapped.engine.last_force[0], expect, atol=1e-6)
    assert np.abs(env.unwrapped.engine.last_force).max() <= 2.0


def test_vecenv_pure_mode_scales_to_the_bound():
    venv = ResidualVecEnv(SharedPolicyVecEnv("bearing", 2, seed=0, conditions="hard"), mode="pure")
    venv.reset()
    a = np.full((8, 2), 0.5, np.float32)
    venv.step(a)
    np.testing.assert_allclose(venv.unwrapped.engine.last_force, 1.0)  # 0.5 · σ_pure = 2 N


def test_vecenv_augments_terminal_observations():
    venv = ResidualVecEnv(SharedPolicyVecEnv("distance", 2, seed=0, max_steps=3), augment=True)
    size, d = venv.size, venv.dim
    assert venv.observation_space.shape == (size + d,)
    obs = venv.reset()
    assert obs.shape == (8, size + d)
    for _ in range(3):
        obs, _, dones, infos = venv.step(np.zeros((8, d), np.float32))
    assert dones.all()
    last = np.stack([infos[k]["terminal_observation"] for k in range(8)])
    assert last.shape == (8, size + d)
    base = venv.controller.batch(last[:, :size].reshape(2, 4, size)).reshape(8, d)
    np.testing.assert_allclose(last[:, size:], base, rtol=1e-6, atol=1e-6)
    assert all(infos[k]["TimeLimit.truncated"] for k in range(8))


def test_out_of_box_and_nan_actions_are_rejected():
    env = ResidualParallelEnv(_pz("distance", None))
    env.reset(seed=0)
    act = {a: np.zeros(2, np.float32) for a in env.agents}
    act["agent_2"] = np.array([1.5, 0.0], np.float32)
    with pytest.raises(ValueError, match=r"outside the unit box"):
        env.step(act)
    act["agent_2"] = np.array([np.nan, 0.0], np.float32)
    with pytest.raises(ValueError, match="not finite"):
        env.step(act)
    with pytest.raises(ValueError, match="missing"):
        env.step({"agent_0": np.zeros(2)})


def test_vecenv_invalid_action_error_names_the_entry():
    """An invalid action of sub-env k = c · N + i gets compose_force's error naming (c, i, j)."""
    venv = ResidualVecEnv(SharedPolicyVecEnv("bearing", 3, seed=2))
    venv.reset()
    bad = np.zeros((12, 2), np.float32)
    bad[7, 1] = -1.5
    with pytest.raises(ValueError, match=r"-1.5 at index \(1, 3, 1\) is outside the unit box"):
        venv.step(bad)

"""The gymnasium form after its episode ends: step() raises ResetNeededError until reset(),
as the PettingZoo and vector forms do (issue 27, item 6)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import formation_envs  # noqa: F401  (registers the gymnasium ids)
from formation_envs.errors import ResetNeededError

GYM_ID = "formation_envs/Distance-v0"


def _collide_next_step(env) -> None:
    """Agents 0 and 1 (they share a constraint) 0.06 apart, closing at 0.3 m/s: after one
    control period (0.05 s) they are 0.045 < collision_radius apart."""
    sim = env.unwrapped.engine.sim
    q, qdot = sim.q.copy(), sim.qdot.copy()
    q[0, 1] = q[0, 0] + np.array([0.06, 0.0])
    qdot[0, 1] = qdot[0, 0] + np.array([-0.3, 0.0])
    sim.set_state(q, qdot)


def _zero(env) -> np.ndarray:
    return np.zeros(env.action_space.shape, dtype=np.float32)


def test_step_after_termination_raises_until_reset():
    env = gym.make(GYM_ID)
    env.reset(seed=0)
    _collide_next_step(env)
    _, _, terminated, truncated, _ = env.step(_zero(env))
    assert terminated and not truncated
    q = env.unwrapped.positions
    for _ in range(2):  # no second collision charge, no terminated=False continuation
        with pytest.raises(ResetNeededError, match="reset"):
            env.step(_zero(env))
    np.testing.assert_array_equal(env.unwrapped.positions, q)  # nothing moved
    env.reset(seed=1)
    _, _, terminated, truncated, _ = env.step(_zero(env))
    assert not terminated and not truncated


def test_step_after_truncation_raises_until_reset():
    env = gym.make(GYM_ID, max_steps=2, max_episode_steps=2)
    env.reset(seed=0)
    env.step(_zero(env))
    _, _, terminated, truncated, _ = env.step(_zero(env))
    assert truncated and not terminated
    with pytest.raises(ResetNeededError):
        env.step(_zero(env))
    env.reset()
    env.step(_zero(env))


def test_the_env_itself_raises_not_only_a_wrapper():
    env = gym.make(GYM_ID, max_steps=1, max_episode_steps=-1).unwrapped
    env.reset(seed=0)
    assert env.step(_zero(env))[3]
    with pytest.raises(ResetNeededError):
        env.step(_zero(env))


def test_gymnasiums_env_checker_still_passes():
    from gymnasium.utils.env_checker import check_env

    check_env(gym.make(GYM_ID, max_steps=3, max_episode_steps=3).unwrapped, skip_render_check=True)

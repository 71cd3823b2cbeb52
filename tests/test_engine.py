"""Engine steps are the same on every path: threaded or not, batched or single."""

from __future__ import annotations

import numpy as np
import pytest
import test_vector  # the batched-equals-single tests, rerun here on the threaded path

from formation_envs import TASKS, core, kernels_numba
from formation_envs.config import make_config
from formation_envs.engine import Engine
from formation_envs.errors import ConfigError
from formation_envs.sb3 import SharedPolicyVecEnv
from formation_envs.vector import FormationVectorEnv

TASK_NAMES = sorted(TASKS)


@pytest.fixture
def threaded(monkeypatch) -> list[int]:
    """Every engine built here without ``threads`` takes the kernel's parallel path for ≥ 2
    copies, with 3 threads (so slices are uneven); records the thread counts of the parallel
    passes (the test fails if none ran)."""
    monkeypatch.setattr(core, "default_threads", lambda: 3)
    monkeypatch.setattr(kernels_numba, "PARALLEL_MIN_COPIES", 2)
    used: list[int] = []
    measure = kernels_numba.measure

    def spy(plan, q, *args):
        if q.shape[0] >= 2 and args[-1] > 1:
            used.append(args[-1])
        return measure(plan, q, *args)

    monkeypatch.setattr(kernels_numba, "measure", spy)
    return used


def record_run(engine: Engine, steps: int, seed: int, states: bool = False) -> list:
    """Seeded resets, random bounded forces, same-step autoresets; every output recorded
    (with ``states``, the plant state q, q̇ after each step too)."""
    b, cfg = engine.num_envs, engine.config
    for c in range(b):
        engine.seed(seed + c, c)
    out = [engine.reset().copy()]
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        force = rng.uniform(-0.5, 0.5, (b, cfg.n_agents, cfg.dim)) * min(cfg.max_force, 20.0)
        res = engine.step(force)
        out += [res.observations.copy(), res.rewards, res.terminated, res.truncated]
        out += [res.infos[k] for k in sorted(res.infos)]
        if states:
            out += [engine.sim.q.copy(), engine.sim.qdot.copy()]
        done = res.terminated | res.truncated
        if done.any():
            out.append(engine.reset(np.flatnonzero(done)).copy())
    return out


@pytest.mark.parametrize("conditions", ["nominal", "hard"])
@pytest.mark.parametrize("task", TASK_NAMES)
def test_threaded_engine_equals_one_thread(task, conditions, threaded):
    """11 copies, 3 threads vs 1: every observation, reward, flag and info bit-identical,
    across autoresets (max_steps = 7) and under the hardest condition bundle."""
    cfg = make_config(task, max_steps=7, conditions=conditions)
    one = record_run(Engine(cfg, 11, threads=1), 20, seed=4)
    assert threaded == []
    three = record_run(Engine(cfg, 11), 20, seed=4)  # the default threads: 3
    assert threaded and set(threaded) == {3}
    assert len(one) == len(three)
    for a, b in zip(one, three, strict=True):
        np.testing.assert_array_equal(a, b)


def test_threaded_engine_at_the_real_crossover():
    """A batch above the real PARALLEL_MIN_COPIES with 2 threads equals 1 thread, including a
    copy that collides (terminated) and one whose state overflows float32 observations."""
    b = kernels_numba.PARALLEL_MIN_COPIES + 7
    cfg = make_config("distance", max_steps=10**6)
    engines = [Engine(cfg, b, threads=t) for t in (1, 2)]
    results = []
    for eng in engines:
        for c in range(b):
            eng.seed(c, c)
        eng.reset()
        q, qdot = eng.sim.q.copy(), eng.sim.qdot.copy()
        q[3, 1] = q[3, 0] + [0.06, 0.0]  # agents 0 and 1 share a constraint: collide
        qdot[3, 1] = qdot[3, 0] + [-0.3, 0.0]
        qdot[b - 2, 2, 0] = 1e39  # finite in float64, not in float32
        eng.sim.set_state(q, qdot)
        results.append(eng.step(np.zeros((b, cfg.n_agents, cfg.dim))))
    one, two = results
    assert one.terminated[3] and one.terminated[b - 2] and one.terminated.sum() == 2
    np.testing.assert_array_equal(one.observations, two.observations)
    assert np.isfinite(two.observations).all()  # the broken copy keeps its last observation
    for key in one.infos:
        np.testing.assert_array_equal(one.infos[key], two.infos[key], err_msg=key)
    np.testing.assert_array_equal(one.rewards, two.rewards)
    np.testing.assert_array_equal(one.terminated, two.terminated)


@pytest.mark.parametrize("task", TASK_NAMES)
def test_batched_rows_equal_single_envs_threaded(task, threaded):
    """The batched-equals-single tests of tests/test_vector.py, on the threaded path."""
    test_vector.test_shared_policy_rows_equal_single_env(task)
    test_vector.test_gym_vector_rows_equal_single_env(task)
    assert threaded


@pytest.mark.parametrize("conditions", ["noisy", "mismatch", "windy", "hard"])
def test_rows_equal_single_env_under_conditions_threaded(conditions, threaded):
    test_vector.test_rows_equal_single_env_under_conditions(conditions)
    assert threaded


def test_threads_argument():
    cfg = make_config("distance")
    assert Engine(cfg, 2, threads=1).sim.threads == 1
    assert FormationVectorEnv("distance", 2, threads=2).engine.sim.threads == 2
    assert SharedPolicyVecEnv("distance", 2, threads=2).engine.sim.threads == 2
    for bad in (0, 2.0, "2"):
        with pytest.raises(ConfigError, match="threads must be a positive integer"):
            FormationVectorEnv("distance", 2, threads=bad)

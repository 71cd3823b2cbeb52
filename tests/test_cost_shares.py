"""Per-agent cost shares (formation_envs.cost_shares): the agents' own terms add up to the
per-step cost c_k, and the per-agent rewards of ``SharedPolicyVecEnv(local_reward=β)`` always
average to the shared reward, terminations included."""

from __future__ import annotations

import numpy as np
import pytest

from baselines import PassivityController
from formation_envs.cost_shares import CostShares, agent_rewards
from formation_envs.errors import ConfigError
from formation_envs.sb3 import SharedPolicyVecEnv
from formation_envs.tasks import TASKS


def _loop_terms(formation, q, qdot, masses, v_star, force, w_u):
    """c_{k,i} written out constraint by constraint (independent of CostShares' matrices)."""
    b, n, _ = q.shape
    out = np.zeros((b, n))
    for i in range(n):
        xi = qdot[:, i] - v_star
        out[:, i] += 0.5 * masses[:, i] * np.sum(xi * xi, axis=1) + w_u * np.sum(
            force[:, i] ** 2, axis=1
        )
    for kind, group in formation.groups.items():
        e = group.error(q)
        cons = [c for c in formation.constraints if c.kind == kind]
        for j, c in enumerate(cons):
            energy = group.spec_type.energy_weight * np.sum(e[:, j].reshape(b, -1) ** 2, axis=1)
            for i in c.members:
                out[:, i] += energy / len(c.members)
    return out


def _noisy_baseline_steps(venv, steps, scale, seed, gain=1.0):
    """``gain`` × the baseline forces plus noise, clipped to the action space: (rewards,
    terminated) per step."""
    ctrl = PassivityController.from_config(venv.config)
    rng = np.random.default_rng(seed)
    bound = float(venv.action_space.high[0])
    obs = venv.reset()
    n, d = venv.n_agents, venv.config.dim
    for _ in range(steps):
        u = gain * ctrl.batch(obs.reshape(venv.num_copies, n, -1)).reshape(-1, d)
        u = np.clip(u + scale * rng.normal(size=u.shape), -bound, bound)
        venv.step_async(u)
        obs, rew, done, infos = venv.step_wait()
        ends = [not infos[k].get("TimeLimit.truncated", True) for k in range(venv.num_envs)]
        yield rew, done & np.array(ends)


@pytest.mark.parametrize("task", list(TASKS))
def test_the_agents_terms_add_up_to_the_step_cost_on_the_nominal_plant(task):
    venv = SharedPolicyVecEnv(task, 6, seed=1)
    cfg, eng, sim = venv.config, venv.engine, venv.engine.sim
    shares = CostShares(cfg.formation, cfg.effort_weight)
    for k, _ in enumerate(_noisy_baseline_steps(venv, 40, 0.5, 0)):
        if k % 10:
            continue
        args = (sim.q, sim.qdot, sim.masses, sim.target_velocity, eng.applied_force)
        terms = shares.terms(*args)
        np.testing.assert_array_equal(shares.terms(*args, sim.constraint_errors()), terms)
        expected = _loop_terms(cfg.formation, *args, cfg.effort_weight)
        np.testing.assert_allclose(terms, expected, rtol=1e-12, atol=1e-15)
        infos = eng.infos(np.einsum("bni,bni->b", eng.applied_force, eng.applied_force))
        cost = infos["hamiltonian"] + cfg.effort_weight * infos["control_effort"]
        np.testing.assert_allclose(terms.sum(axis=1), cost, rtol=1e-10)
        assert (terms >= 0).all()


@pytest.mark.parametrize("conditions", [None, "hard"])
@pytest.mark.parametrize("task", list(TASKS))
def test_agent_rewards_average_to_the_shared_reward_through_terminations(task, conditions):
    kw = {"collision_radius": 0.3}  # so that some episodes collide and are charged
    if conditions is not None:
        kw["conditions"] = conditions
    shared = SharedPolicyVecEnv(task, 8, seed=7, **kw)
    local = SharedPolicyVecEnv(task, 8, seed=7, local_reward=0.75, **kw)
    n = shared.n_agents
    crashes = 0
    for (r0, d0), (r1, d1) in zip(
        _noisy_baseline_steps(shared, 300, 10.0, 2, gain=0.0),  # random forces
        _noisy_baseline_steps(local, 300, 10.0, 2, gain=0.0),
        strict=True,
    ):
        np.testing.assert_array_equal(d0, d1)
        assert np.isfinite(r1).all()
        np.testing.assert_allclose(r1.reshape(-1, n).mean(axis=1), r0[::n], rtol=1e-9, atol=1e-12)
        crashes += int(d0.sum())
    assert crashes > 0


def test_weight_zero_is_the_shared_reward_exactly_and_the_split_follows_the_terms():
    a = SharedPolicyVecEnv("distance", 4, seed=0, conditions="hard")
    b = SharedPolicyVecEnv("distance", 4, seed=0, conditions="hard", local_reward=0.0)
    for (ra, _), (rb, _) in zip(
        _noisy_baseline_steps(a, 50, 0.3, 1), _noisy_baseline_steps(b, 50, 0.3, 1), strict=True
    ):
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(ra.reshape(-1, a.n_agents), np.repeat(ra[::4, None], 4, 1))
    team, step = np.array([-3.0]), np.array([-2.0])  # 1.0 of the team reward is a charge
    terms = np.array([[3.0, 1.0, 0.0, 0.0]])  # agent 0 carries 3/4 of the cost
    r = agent_rewards(team, step, terms, 1.0)
    np.testing.assert_allclose(r, [[-3.0 - 2.0 * 2.0, -3.0 + 0.0, -3.0 + 2.0, -3.0 + 2.0]])
    broken = agent_rewards(team, step, np.array([[np.nan, 1.0, 0.0, 0.0]]), 1.0)
    np.testing.assert_array_equal(broken, np.full((1, 4), -3.0))


@pytest.mark.parametrize("bad", [-0.1, 1.01, float("nan"), "0.5", None, True])
def test_a_bad_weight_is_refused_by_name(bad):
    with pytest.raises(ConfigError, match="local_reward must be a number in"):
        SharedPolicyVecEnv("distance", 2, local_reward=bad)

"""formation_rl.evaluation: the batched episode costs agree with independent rollouts."""

from __future__ import annotations

import numpy as np
import pytest

from baselines import PassivityController
from formation_envs.env import FormationParallelEnv
from formation_rl.config import TrainConfig
from formation_rl.evaluation import env_fingerprint, episode_costs


def _single_env_cost(task, seed, **kw):
    """−Σr of one episode of the clipped baseline on a single PettingZoo env."""
    env = FormationParallelEnv(task, **kw)
    ctrl = PassivityController(env, saturate=True)
    obs, _ = env.reset(seed=seed)
    cost = 0.0
    while env.agents:
        obs, rew, *_ = env.step(ctrl(obs))
        cost -= rew["agent_0"]
    return cost


def test_batched_costs_match_single_episodes_and_the_fingerprint():
    cfg = TrainConfig(
        task="angle", conditions="hard", curve_episodes=3, env_kwargs={"max_steps": 30}
    )
    env = FormationParallelEnv("angle", conditions="hard", max_steps=30)
    costs = episode_costs(PassivityController(env, saturate=True), cfg, 3, seed=7)
    expect = [_single_env_cost("angle", 7 + j, conditions="hard", max_steps=30) for j in range(3)]
    np.testing.assert_allclose(costs, expect, rtol=1e-9)
    ref = episode_costs(PassivityController(env, saturate=True), cfg, 3)
    np.testing.assert_allclose(env_fingerprint(cfg), [ref.mean(), ref.std()], rtol=1e-12)


def test_verdict_states_the_paired_change_and_terminations():
    from types import SimpleNamespace

    from formation_rl.evaluation import verdict

    def eps(costs, ended=()):
        return [SimpleNamespace(cost=c, terminated=k in ended) for k, c in enumerate(costs)]

    line = verdict("ppo residual", eps([1.0, 2.0, 3.0, 2.0]), "baseline", eps([2, 2, 4, 4], [1]))
    total = (1 + 2 + 3 + 2) / (2 + 2 + 4 + 4) - 1
    assert f"{abs(total):.1%} cheaper" in line
    assert "episode cost 2 against the baseline's 3" in line
    assert "0 vs 1 terminated early" in line and "same 4 episodes" in line
    assert "dearer" in verdict("a", eps([3.0, 3.0]), "b", eps([1.0, 2.0]))
    with pytest.raises(ValueError, match="same episodes"):
        verdict("a", eps([1.0]), "b", eps([1.0, 2.0]))


def test_a_run_prints_its_verdict_and_directory_not_the_wide_table(ppo_run_output):
    out, printed = ppo_run_output
    lines = printed.strip().splitlines()
    assert lines[-2].startswith("verdict: ppo residual: episode cost ")
    assert lines[-1].startswith(f"run directory: {out}")
    assert "| paper baseline |" not in printed  # the table is in evaluation.md
    table = (out / "evaluation.md").read_text()
    assert lines[-2].removeprefix("verdict: ") in table and "| paper baseline |" in table


def test_the_tuned_baseline_joins_the_comparison_where_gains_are_tuned():
    from formation_rl.trainer import _tuned_reference

    assert _tuned_reference(TrainConfig(task="distance", conditions="hard")) == {
        "tuned baseline": "tuned"
    }
    assert _tuned_reference(TrainConfig(task="bearing", conditions=None)) == {
        "tuned baseline": "tuned"
    }
    # tuned on the benchmark's random starts and horizon only; not for other bundles
    assert _tuned_reference(TrainConfig(task="distance", conditions="windy")) == {}
    assert _tuned_reference(TrainConfig(task="distance", env_kwargs={"max_steps": 20})) == {}
    assert _tuned_reference(TrainConfig(task="distance", preset="paper")) == {}

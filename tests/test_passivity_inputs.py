"""PassivityController(observations dict): a wrong observation is a clear error naming its
agent, never NaN forces or forces of the wrong shape (issue 27, item 5)."""

from __future__ import annotations

import numpy as np
import pytest

from baselines import PassivityController
from formation_envs import bearing_v0, distance_v0


@pytest.fixture(scope="module")
def setup():
    env = distance_v0.parallel_env(preset="paper")
    obs, _ = env.reset(seed=0)
    return PassivityController(env), obs, env.unwrapped.layout.size


def _with(obs, agent, value):
    out = dict(obs)
    out[agent] = value
    return out


BAD_SHAPES = {
    "short": lambda size: np.zeros(size - 1),
    "long": lambda size: np.zeros(size + 1),
    "empty": lambda size: np.zeros(0),
    "row": lambda size: np.zeros((1, size)),
    "two": lambda size: np.zeros((2, size)),
    "scalar": lambda size: np.float32(1.0),
}


@pytest.mark.parametrize("make", BAD_SHAPES.values(), ids=BAD_SHAPES)
def test_a_wrongly_shaped_observation_names_its_agent(setup, make):
    ctrl, obs, size = setup
    with pytest.raises(ValueError, match=rf"observations\['agent_2'\] must have shape \({size},\)"):
        ctrl(_with(obs, "agent_2", make(size)))


def test_every_observation_wrong_the_same_way_is_still_an_error(setup):
    """All agents short by one: np.stack alone would accept it and return forces."""
    ctrl, obs, size = setup
    with pytest.raises(ValueError, match="must have shape"):
        ctrl({a: np.asarray(o)[:-1] for a, o in obs.items()})
    with pytest.raises(ValueError, match="must have shape"):
        ctrl({"agent_0": np.zeros(size + 3)})


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_a_non_finite_observation_is_an_error_not_nan_forces(setup, value):
    ctrl, obs, _ = setup
    bad = np.array(obs["agent_1"], dtype=float)
    bad[0] = value
    with pytest.raises(ValueError, match=r"\['agent_1'\] are not finite"):
        ctrl(_with(obs, "agent_1", bad))


@pytest.mark.parametrize("bad", ["text", None, 1 + 1j], ids=["str", "None", "complex"])
def test_a_non_numeric_observation_is_a_type_error(setup, bad):
    ctrl, obs, size = setup
    with pytest.raises(TypeError, match=r"observations\['agent_3'\] must be real numbers"):
        ctrl(_with(obs, "agent_3", np.full(size, bad)))


@pytest.mark.parametrize("bad", [None, [1.0, 2.0], "obs"])
def test_observations_must_be_a_dict(setup, bad):
    ctrl, _, _ = setup
    with pytest.raises(TypeError, match="dict agent -> observation"):
        ctrl(bad)
    with pytest.raises(TypeError, match="dict agent -> observation"):
        ctrl(np.zeros((4, setup[2])))


def test_good_observations_give_the_batch_forces(setup):
    """Lists, float32, a subset of the agents: the same forces as batch(), shape (d,) each."""
    ctrl, obs, _ = setup
    stacked = np.stack([obs[a] for a in ctrl.agents])
    ref = ctrl.batch(stacked).astype(np.float32)
    out = ctrl({a: np.asarray(o).tolist() for a, o in obs.items()})
    for k, a in enumerate(ctrl.agents):
        assert out[a].shape == (2,) and out[a].dtype == np.float32
        np.testing.assert_allclose(out[a], ref[k], rtol=1e-6, atol=1e-6)
    sub = ctrl({"agent_2": obs["agent_2"]})
    np.testing.assert_allclose(sub["agent_2"], ref[2], rtol=1e-6, atol=1e-6)
    assert ctrl({}) == {}


def test_a_finished_episode_steps_with_empty_dicts():
    env = bearing_v0.parallel_env(preset="paper", max_steps=2)
    ctrl = PassivityController(env)
    obs, _ = env.reset(seed=0)
    while env.agents:
        obs, *_ = env.step(ctrl(obs))
    assert not env.agents
    assert env.step(ctrl({}))[0] == {}

"""Edge inputs a new user tried (issue 11 items 7 and 10, and what the fuzzer found): starts
whose observations would overflow, non-real actions, stepping before reset(), and states whose
H^cl overflows while the positions are finite."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from formation_envs import Displacement, Distance, Formation, displacement_v0, distance_v0
from formation_envs.config import MAX_MAGNITUDE, make_config
from formation_envs.engine import Engine
from formation_envs.errors import (
    ActionError,
    ArgumentTypeError,
    ConfigError,
    FormationError,
    ResetNeededError,
)
from formation_envs.gym_env import FormationGymEnv
from formation_envs.sb3 import SharedPolicyVecEnv
from formation_envs.vector import FormationVectorEnv

PAPER_START = np.array([[1.0, 1.0], [2.0, 1.0], [2.0, 2.0], [3.0, 2.0]])


# ---------------------------------------------------------------------------- item 7: starts
@pytest.mark.parametrize("scale", [1e100, 1e20, 2 * MAX_MAGNITUDE])
def test_huge_initial_positions_are_rejected_at_construction(scale):
    with pytest.raises(ConfigError, match="initial_positions must have magnitude"):
        displacement_v0.parallel_env(initial_positions=PAPER_START * scale)


def test_initial_positions_within_the_bound_give_finite_observations():
    scale = MAX_MAGNITUDE / PAPER_START.max()
    env = displacement_v0.parallel_env(initial_positions=PAPER_START * scale)
    obs, infos = env.reset(seed=0)
    assert all(np.all(np.isfinite(o)) for o in obs.values())
    assert np.isfinite(infos["agent_0"]["hamiltonian"])


def test_huge_initial_positions_in_reset_options_are_rejected():
    env = displacement_v0.parallel_env()
    with pytest.raises(ConfigError, match="initial_positions must have magnitude"):
        env.reset(seed=0, options={"initial_positions": PAPER_START * 1e100})


@pytest.mark.parametrize("v", [[1e200, 0.0], [0.0, -1e10]])
def test_huge_target_velocity_is_rejected(v):
    with pytest.raises(ConfigError, match="target_velocity must have magnitude"):
        distance_v0.parallel_env(preset="paper", target_velocity=v)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"masses": 1e300}, "masses"),
        ({"friction": 1e12}, "friction"),
        ({"dt": 1e12, "max_steps": 1}, "dt"),
        ({"effort_weight": 1e300}, "effort_weight"),
        ({"obs_noise_std": 1e30}, "obs_noise_std"),
        ({"mass_range": (0.5, 1e300)}, "mass_range"),
        ({"friction_range": (0.0, 1e20)}, "friction_range"),
        ({"start_noise": 1e300}, "start_noise"),
        ({"masses": 5e-324, "friction": 1.0}, "masses"),
    ],
)
def test_magnitudes_beyond_the_bound_are_named(kwargs, name):
    with pytest.raises(ConfigError, match=name):
        make_config("distance", **kwargs)


def test_a_huge_formation_is_rejected_by_name():
    links = [Displacement(0, 1), Displacement(1, 2), Displacement(2, 3)]
    far = Formation.from_shape(PAPER_START * 1e12, links)
    with pytest.raises(ConfigError, match="formation"):
        make_config("displacement", formation=far)


def test_engine_reset_backstop_names_the_reset_option(monkeypatch):
    """Past make_config's bounds (lifted here), reset still refuses a start whose float32
    observation overflows, instead of returning inf."""
    eng = Engine(make_config("displacement"), 1)
    monkeypatch.setattr("formation_envs.config.MAX_MAGNITUDE", np.inf)
    far = PAPER_START * 1e39  # finite float64; relative positions beyond float32
    with pytest.raises(ConfigError, match="reset option initial_positions"):
        eng.reset(initial_positions=far)  # compiled: no numpy overflow warning on the way
    with pytest.raises(ResetNeededError):  # a refused start is no episode
        eng.step(np.zeros((1, 4, 2)))


# ---------------------------------------------------------------------------- item 10: actions
def paper_env():
    env = distance_v0.parallel_env(preset="paper")
    env.reset(seed=0)
    return env


def with_agent_1(env, value) -> dict:
    actions = {a: np.zeros(2) for a in env.agents}
    actions["agent_1"] = value
    return actions


@pytest.mark.parametrize(
    ("value", "pattern"),
    [
        (np.array([1 + 2j, 0]), "agent_1 must be real numbers.*complex"),
        (np.array([1.0, 0.0], dtype=complex), "agent_1 must be real numbers.*complex"),
        (["1", "2"], "agent_1 must be real numbers.*strings"),
        (["a", "b"], "agent_1 must be real numbers.*strings"),
        ("ab", "agent_1 must be real numbers.*strings"),
        (None, "agent_1 must be a real number, got None"),
        ([None, 1.0], "agent_1 must be a real number, got None"),
        ([[1.0], 2.0], "agent_1 must be an array of numbers"),
    ],
)
def test_non_real_parallel_actions_name_the_agent(value, pattern):
    env = paper_env()
    q = env.unwrapped.positions
    with pytest.raises(ActionError, match=pattern):
        env.step(with_agent_1(env, value))
    np.testing.assert_array_equal(env.unwrapped.positions, q)  # nothing moved


def test_bool_and_int_actions_are_numbers():
    """bool and int cast to float without loss (as gymnasium's Box.contains has it)."""
    a, b = paper_env(), paper_env()
    ra = a.step(with_agent_1(a, np.array([True, False])))[1]
    rb = b.step(with_agent_1(b, np.array([1.0, 0.0])))[1]
    assert ra == rb


def test_numeric_actions_give_the_same_step_whatever_the_real_dtype():
    envs = [paper_env() for _ in range(3)]
    outs = [
        e.step(with_agent_1(e, v))[1]["agent_0"]
        for e, v in zip(
            envs, [np.array([2, -1]), [2.0, -1.0], np.array([2, -1], np.float32)], strict=True
        )
    ]
    assert outs[0] == outs[1] == outs[2]


def test_gym_and_vector_actions_name_agent_and_copy():
    g = FormationGymEnv("distance", preset="paper")
    g.reset(seed=0)
    bad = np.zeros(8, dtype=object)
    bad[5] = "x"  # agent 2 (entries 4, 5), copy 0
    with pytest.raises(ActionError, match=r"agent_2 \(copy 0\)"):
        g.step(bad)
    with pytest.raises(ActionError, match="complex"):
        g.step(np.zeros(8, dtype=complex))
    v = FormationVectorEnv("distance", 3, preset="paper")
    v.reset(seed=0)
    bad = np.zeros((3, 8), dtype=object)
    bad[2, 7] = None  # copy 2, agent 3
    with pytest.raises(ActionError, match=r"agent_3 \(copy 2\)"):
        v.step(bad)
    s = SharedPolicyVecEnv("distance", 2, preset="paper")
    s.reset()
    bad = np.zeros((8, 2), dtype=object)
    bad[5, 0] = "1.0"  # sub-env 5 = copy 1, agent 1
    with pytest.raises(ActionError, match=r"agent_1 \(copy 1\)"):
        s.step(bad)
    with pytest.raises(ActionError, match="action"):
        s.step(None)


def test_engine_rejects_complex_force_directly():
    eng = Engine(make_config("distance", preset="paper"), 2)
    eng.reset()
    with pytest.raises(ActionError, match="complex"):
        eng.step(np.zeros((2, 4, 2), dtype=complex))


@pytest.mark.parametrize("form", ["gym", "vector", "sb3", "parallel", "engine"])
def test_step_before_reset_raises(form):
    if form == "gym":
        env = FormationGymEnv("distance", preset="paper")
        act = np.zeros(8)
    elif form == "vector":
        env = FormationVectorEnv("distance", 2, preset="paper")
        act = np.zeros((2, 8))
    elif form == "sb3":
        env = SharedPolicyVecEnv("distance", 2, preset="paper")
        act = np.zeros((8, 2))
    elif form == "parallel":
        env = distance_v0.parallel_env(preset="paper")
        act = {f"agent_{i}": np.zeros(2) for i in range(4)}
    else:
        env = Engine(make_config("distance", preset="paper"), 2)
        act = np.zeros((2, 4, 2))
    with pytest.raises(ResetNeededError, match=r"call reset\(\) first"):
        env.step(act)
    assert issubclass(ResetNeededError, RuntimeError) and issubclass(
        ResetNeededError, FormationError
    )


def test_vector_partial_reset_before_full_reset_names_the_copies():
    v = FormationVectorEnv("distance", 3, preset="paper")
    v.reset(seed=0, options={"reset_mask": np.array([True, False, True])})
    with pytest.raises(ResetNeededError, match=r"copies \[1\]"):
        v.step(np.zeros((3, 8)))
    v.reset(seed=0, options={"reset_mask": np.array([False, True, False])})
    v.step(np.zeros((3, 8)))  # every copy has an episode now


def test_gym_make_still_enforces_order_with_gymnasiums_error():
    env = gymnasium.make("formation_envs/Distance-v0", preset="paper")
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.step(env.action_space.sample())


# ---------------------------------------------------------------------------- fuzzer findings
def test_an_overflowing_hamiltonian_freezes_the_copy_with_finite_infos():
    """gust_std = 1e200: the state stays finite float64 but H^cl overflows. The copy ends, and
    its observation and infos are those of the last finite state; its reward is the honest
    charge of an early end (docs/theory.md §9): the rest of the horizon at the worst finite
    per-step cost, here H^cl(s_0), so −dt · T · H^cl(s_0), finite."""
    env = distance_v0.parallel_env(preset="paper", gust_std=1e200)
    _, infos0 = env.reset(seed=0)
    h0 = infos0["agent_0"]["hamiltonian"]
    cfg = env.unwrapped.config
    q0 = env.unwrapped.positions
    with np.errstate(over="ignore"):
        obs, rewards, terms, _, infos = env.step({a: np.zeros(2) for a in env.agents})
    assert all(terms.values())
    assert np.isfinite(rewards["agent_0"])
    assert rewards["agent_0"] == pytest.approx(-cfg.dt * cfg.max_steps * h0, rel=1e-12)
    np.testing.assert_array_equal(env.unwrapped.positions, q0)
    for a in obs:
        assert np.all(np.isfinite(obs[a]))
        assert all(np.all(np.isfinite(v)) for v in infos[a].values())


def test_a_preset_that_is_not_a_string_is_a_type_error():
    with pytest.raises(ArgumentTypeError, match="preset"):
        distance_v0.parallel_env(preset=[])


def test_allow_flexible_must_be_a_bool():
    with pytest.raises(ArgumentTypeError, match="allow_flexible"):
        distance_v0.parallel_env(allow_flexible="no")


def test_a_formation_of_the_wrong_type_is_a_config_error_naming_formation():
    other = displacement_v0.parallel_env().config.formation
    with pytest.raises(ConfigError, match="formation: the distance task takes"):
        distance_v0.parallel_env(formation=other)


def test_a_flexible_formation_is_a_config_error_naming_formation():
    square = PAPER_START[[0, 1, 3, 2]]
    flexible = Formation.from_shape(square, [Distance(0, 1), Distance(1, 2), Distance(2, 3)])
    with pytest.raises(ConfigError, match="formation: .*unique shape"):
        distance_v0.parallel_env(formation=flexible)


def test_a_preset_start_too_close_for_collision_radius_names_it():
    with pytest.raises(ConfigError, match="start of preset 'paper'.*collision_radius"):
        distance_v0.parallel_env(preset="paper", collision_radius=1e3)


def test_a_negative_zero_friction_range_is_zero():
    """numpy's uniform(0.0, −0.0) raises "high - low < 0"; (0.0, −0.0) is the empty range at 0."""
    env = distance_v0.parallel_env(preset="paper", friction_range=[0.0, -0.0])
    env.reset(seed=0)
    np.testing.assert_array_equal(env.unwrapped.sim.friction, 0.0)


@pytest.mark.parametrize(
    "constraint",
    [Distance(0, 1, 1e300), Displacement(0, 1, (1e308, 1e308))],
    ids=["distance", "displacement"],
)
def test_a_target_whose_square_overflows_is_rejected_by_formation(constraint):
    """Before: scipy's least_squares raised "Residuals are not finite in the initial point"."""
    with pytest.raises(ValueError, match="target magnitude must be") as info:
        Formation(3, 2, [constraint, Distance(1, 2, 1.0), Distance(0, 2, 1.0)])
    assert "formation_envs" in info.traceback[-1].path.parts

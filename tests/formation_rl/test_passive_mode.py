"""mode="passive" in every env form, the run policy and training (formation_rl.tank)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from rl_helpers import MAX_STEPS  # noqa: E402

import formation_envs  # noqa: E402
from baselines import PassivityController  # noqa: E402
from baselines.evaluate import main as evaluate_main  # noqa: E402
from formation_envs.env import FormationParallelEnv  # noqa: E402
from formation_envs.perturbations import saturate  # noqa: E402
from formation_envs.sb3 import SharedPolicyVecEnv  # noqa: E402
from formation_rl.policy import load_run_policy  # noqa: E402
from formation_rl.tank import DEFAULT_CAPACITY, DEFAULT_INITIAL  # noqa: E402
from formation_rl.wrappers import ResidualGymWrapper, ResidualParallelEnv, ResidualVecEnv  # noqa: E402

GYM_ID = {task: gid for gid, task in formation_envs.GYM_IDS.items()}
STEPS = 30
SEED = 11


def _adversary(obs, d):
    """a_i = ξ_i / |ξ_i| from the learner observation (its first d entries)."""
    xi = np.asarray(obs, dtype=float)[..., :d]
    return (xi / np.maximum(np.linalg.norm(xi, axis=-1, keepdims=True), 1e-12)).astype(np.float32)


@pytest.mark.parametrize("conditions", [None, "hard"])
def test_zero_residual_is_the_baseline_and_leaves_the_tank(conditions):
    kw = {} if conditions is None else {"conditions": conditions}
    ref = FormationParallelEnv("distance", **kw)
    ctrl = PassivityController(ref, saturate=True)
    env = ResidualParallelEnv(FormationParallelEnv("distance", **kw), "passive")
    obs_ref, _ = ref.reset(seed=SEED)
    obs, infos = env.reset(seed=SEED)
    size = ref.layout.size
    assert env.observation_space("agent_0").shape == (size + 1,)
    for _ in range(STEPS):
        for a in env.agents:
            np.testing.assert_array_equal(obs[a][:size], obs_ref[a])
            assert obs[a][-1] == np.float32(DEFAULT_INITIAL / DEFAULT_CAPACITY)
            assert infos[a]["tank"] == DEFAULT_INITIAL
        obs_ref, *_ = ref.step(ctrl(obs_ref))
        obs, _, _, _, infos = env.step({a: np.zeros(2, np.float32) for a in env.agents})
        np.testing.assert_array_equal(env.unwrapped.positions, ref.unwrapped.positions)


@pytest.mark.parametrize("conditions", [None, "saturated"])
def test_three_forms_agree_on_forces_and_tanks(conditions):
    """PettingZoo, gymnasium and copy 0 of the VecEnv: same trajectory, same tank levels."""
    kw = {} if conditions is None else {"conditions": conditions}
    pz = ResidualParallelEnv(FormationParallelEnv("bearing", **kw), "passive", scale=3.0)
    gy = ResidualGymWrapper(gym.make(GYM_ID["bearing"], **kw), "passive", scale=3.0)
    ve = ResidualVecEnv(SharedPolicyVecEnv("bearing", 2, seed=SEED, **kw), "passive", scale=3.0)
    n, d = 4, 2
    o_pz, i_pz = pz.reset(seed=SEED)
    o_gy, i_gy = gy.reset(seed=SEED)
    o_ve = ve.reset().reshape(2, n, -1)
    spent = False
    for _ in range(STEPS):
        stacked = np.stack([o_pz[a] for a in pz.possible_agents])
        np.testing.assert_array_equal(stacked, o_gy.reshape(n, -1))
        np.testing.assert_array_equal(stacked, o_ve[0])
        act = _adversary(stacked, d)
        o_pz, _, _, _, i_pz = pz.step(dict(zip(pz.possible_agents, act, strict=True)))
        o_gy, _, _, _, i_gy = gy.step(act.reshape(-1))
        flat, _, _, i_ve = ve.step(np.concatenate([act, _adversary(o_ve[1], d)]))
        o_ve = flat.reshape(2, n, -1)
        levels = np.array([i_pz[a]["tank"] for a in pz.possible_agents])
        np.testing.assert_array_equal(levels, i_gy["tank"])
        np.testing.assert_array_equal(levels, [i_ve[k]["tank"] for k in range(n)])
        np.testing.assert_array_equal(pz.unwrapped.positions, gy.unwrapped.positions)
        np.testing.assert_array_equal(pz.unwrapped.positions, ve.venv.positions[0])
        assert np.all(levels >= 0)
        spent |= bool(levels.min() < DEFAULT_INITIAL)
    assert spent  # the adversary did draw on the tanks


def test_vecenv_refills_finished_copies_and_reports_their_end():
    ve = ResidualVecEnv(SharedPolicyVecEnv("distance", 2, seed=3, max_steps=5), "passive", 3.0)
    obs = ve.reset()
    for _ in range(5):
        obs, _, dones, infos = ve.step(_adversary(obs, 2))
    assert dones.all()
    end = np.array([i["tank"] for i in infos])
    assert end.min() < DEFAULT_INITIAL  # spent during the episode
    last = np.array([i["terminal_observation"][-1] for i in infos])
    np.testing.assert_allclose(last, end / DEFAULT_CAPACITY, rtol=1e-6)
    np.testing.assert_array_equal(obs[:, -1], np.float32(DEFAULT_INITIAL / DEFAULT_CAPACITY))
    np.testing.assert_array_equal(ve.tanks.levels, DEFAULT_INITIAL)


def test_augment_and_tank_observation_order():
    env = ResidualVecEnv(SharedPolicyVecEnv("distance", 1, seed=0), "passive", augment=True)
    obs = env.reset()
    raw = env.venv.engine.last_obs[0]
    size = env.size
    assert obs.shape == (4, size + 2 + 1)
    np.testing.assert_array_equal(obs[:, :size], raw)
    np.testing.assert_allclose(obs[:, size : size + 2], env.controller.batch(raw[None])[0], 1e-6)
    np.testing.assert_array_equal(obs[:, -1], np.float32(0.5))


# ------------------------------------------------------------------------------ training
@pytest.fixture(scope="module")
def passive_run(tmp_path_factory, tiny_train):
    out = tmp_path_factory.mktemp("runs") / "passive"
    info = tiny_train(out, "--mode", "passive", timesteps=512)
    return out, info


def test_passive_run_trains_saves_and_loads(passive_run):
    out, info = passive_run
    assert info["status"] == "done" and info["action_map"]["mode"] == "passive"
    assert info["action_map"]["tank_capacity"] == DEFAULT_CAPACITY
    policy = load_run_policy(out)
    assert policy.tanks is not None
    assert policy.model.observation_space.shape == (policy.obs_size + 1,)
    env = FormationParallelEnv("displacement", conditions="hard", max_steps=MAX_STEPS)
    obs, _ = env.reset(seed=0)
    stacked = np.stack([obs[a] for a in env.possible_agents])
    policy.reset(np.arange(3))  # the batched evaluator's hook: 3 copies start an episode
    assert policy.tanks.levels.shape == (3, 4)
    for _ in range(5):
        u = policy.batch(stacked[None].repeat(3, 0))
        assert u.shape == (3, 4, 2) and np.abs(u).max() <= 2.0
    assert np.all(policy.tanks.levels >= 0) and np.all(policy.tanks.levels <= DEFAULT_CAPACITY)
    policy.tanks.levels[:] = 0.123
    policy.reset(np.array([1]))
    np.testing.assert_array_equal(policy.tanks.levels[:, 0], [0.123, DEFAULT_INITIAL, 0.123])
    env.step(policy(obs))  # the PettingZoo call path (one copy: fresh tanks)
    assert policy.tanks.levels.shape == (1, 4)


def test_passive_policy_with_an_empty_tank_is_the_baseline(passive_run):
    out, _ = passive_run
    policy = load_run_policy(out)
    env = FormationParallelEnv("displacement", conditions="hard", max_steps=MAX_STEPS)
    obs, _ = env.reset(seed=4)
    stacked = np.stack([obs[a] for a in env.possible_agents])[None]
    policy.reset(np.arange(1))
    policy.tanks.levels[:] = 0.0
    # what the plant would receive from the baseline alone: its float32 command
    base = PassivityController(env, saturate=True).batch(stacked).astype(np.float32)
    u = policy.batch(stacked)
    # with T_i = 0 only residuals that do no positive work survive: W_i(s) ≤ 0, with the
    # applied share (actuator: |u| ≤ 2 N) and the nominal plant (m = 1, D^r = 0)
    dt = env.unwrapped.config.dt
    applied, applied_base = saturate(u, 2.0, "norm")[0], saturate(base, 2.0, "norm")[0]
    delta = dt * stacked[..., :2] + dt**2 / 2 * applied
    assert np.all(np.einsum("bni,bni->bn", applied - applied_base, delta) <= 1e-12)
    np.testing.assert_array_equal(policy.tanks.levels >= 0, True)


def test_passive_run_evaluates(passive_run, capsys):
    out, _ = passive_run
    evaluate_main(
        [
            "--task", "displacement", "--conditions", "hard", "--policy", str(out),
            "--episodes", "2", "--max-steps", str(MAX_STEPS), "--no-progress",
        ]
    )  # fmt: skip
    assert "displacement" in capsys.readouterr().out


def test_passive_centralised_route(tmp_path, tiny_train):
    out = tmp_path / "central-passive"
    info = tiny_train(out, "--mode", "passive", "--centralised", "--hp", "batch_size=128",
                      timesteps=256)  # fmt: skip
    assert info["status"] == "done"
    policy = load_run_policy(out)
    assert policy.model.observation_space.shape == (4 * (policy.obs_size + 1),)
    env = FormationParallelEnv("displacement", conditions="hard", max_steps=MAX_STEPS)
    obs, _ = env.reset(seed=1)
    env.step(policy(obs))


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--mode", "passive", "--tank-capacity", "0"], "--tank-capacity: tank_capacity must"),
        (["--mode", "passive", "--tank-initial", "5"], "--tank-initial: tank_initial 5.0 J"),
        (["--mode", "passive", "--tank-initial", "nan"], "--tank-initial: tank_initial must"),
        (["--tank-capacity", "1"], "--tank-capacity: tank_capacity/tank_initial need mode="),
    ],
)
def test_bad_tank_flags_are_named(tmp_path, capsys, argv, needle):
    from formation_rl.cli import main

    out = tmp_path / "x"
    with pytest.raises(SystemExit):
        main([*argv, "--out", str(out), "--no-progress", "--no-eval"])
    assert needle in capsys.readouterr().err
    assert not out.exists()


def test_tank_flags_reach_the_run(tmp_path, tiny_train):
    out = tmp_path / "small-tank"
    info = tiny_train(out, "--mode", "passive", "--tank-capacity", "0.5", "--tank-initial",
                      "0.25", timesteps=256)  # fmt: skip
    assert (info["action_map"]["tank_capacity"], info["action_map"]["tank_initial"]) == (0.5, 0.25)
    policy = load_run_policy(out)
    assert (policy.tanks.capacity, policy.tanks.initial) == (0.5, 0.25)

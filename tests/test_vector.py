"""Vector environments: batched rows equal single runs, autoreset semantics, SB3 conventions."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from baselines import PassivityController
from formation_envs import TASKS
from formation_envs.core import FormationSim
from formation_envs.env import FormationParallelEnv
from formation_envs.formation import closest_pair
from formation_envs.gym_env import FormationGymEnv
from formation_envs.sb3 import SharedPolicyVecEnv
from formation_envs.shapes import ring
from formation_envs.vector import FormationVectorEnv, make_vector_env

TASK_NAMES = sorted(TASKS)
_ROOT = pathlib.Path(__file__).resolve().parents[1]
SEED = 11
B = 3
MAX_STEPS = 6  # short episodes: 14 steps cross two autoresets
STEPS = 14


def _actions(rng: np.random.Generator, b: int, n: int, d: int) -> np.ndarray:
    return rng.uniform(-2.0, 2.0, size=(b, n, d))


@pytest.mark.parametrize("task", TASK_NAMES)
def test_shared_policy_rows_equal_single_env(task):
    """Copy c of the SB3 VecEnv == a PettingZoo env reset with seed + c, across autoresets."""
    venv = SharedPolicyVecEnv(task, B, seed=SEED, max_steps=MAX_STEPS)
    n, d = venv.n_agents, venv.config.dim
    singles = [FormationParallelEnv(task, max_steps=MAX_STEPS) for _ in range(B)]
    single_obs = [e.reset(seed=SEED + c)[0] for c, e in enumerate(singles)]
    obs = venv.reset()
    rng = np.random.default_rng(0)
    resets = 0
    for _ in range(STEPS):
        for c, e in enumerate(singles):
            np.testing.assert_array_equal(
                obs[c * n : (c + 1) * n], np.stack([single_obs[c][a] for a in e.possible_agents])
            )
        force = _actions(rng, B, n, d)
        obs, rewards, dones, infos = venv.step(force.reshape(B * n, d).astype(np.float32))
        for c, e in enumerate(singles):
            u = {a: force[c, i].astype(np.float32) for i, a in enumerate(e.possible_agents)}
            o, r, te, tr, inf = e.step(u)
            k = c * n
            assert rewards[k] == r["agent_0"]
            assert dones[k] == (te["agent_0"] or tr["agent_0"])
            for key, value in inf["agent_0"].items():
                assert infos[k][key] == value, key
            if dones[k]:
                resets += 1
                assert infos[k]["TimeLimit.truncated"] == tr["agent_0"]
                for i, a in enumerate(e.possible_agents):
                    np.testing.assert_array_equal(infos[k + i]["terminal_observation"], o[a])
                o, _ = e.reset()
            single_obs[c] = o
    assert resets >= B  # every copy went through at least one autoreset


@pytest.mark.parametrize("conditions", ["noisy", "mismatch", "windy", "hard"])
def test_rows_equal_single_env_under_conditions(conditions):
    """Perturbations draw from each copy's own stream too: rows still equal single runs."""
    venv = SharedPolicyVecEnv("distance", B, seed=SEED, max_steps=MAX_STEPS, conditions=conditions)
    n = venv.n_agents
    singles = [
        FormationParallelEnv("distance", max_steps=MAX_STEPS, conditions=conditions)
        for _ in range(B)
    ]
    single_obs = [e.reset(seed=SEED + c)[0] for c, e in enumerate(singles)]
    obs = venv.reset()
    rng = np.random.default_rng(2)
    zero = np.zeros(venv.layout.size, dtype=np.float32)  # a removed agent observes zeros
    for _ in range(STEPS):
        for c, e in enumerate(singles):
            want = np.stack([single_obs[c].get(a, zero) for a in e.possible_agents])
            np.testing.assert_array_equal(obs[c * n : (c + 1) * n], want)
        force = _actions(rng, B, n, 2)
        obs, rewards, _, _ = venv.step(force.reshape(B * n, 2).astype(np.float32))
        for c, e in enumerate(singles):
            u = {
                a: force[c, i].astype(np.float32)
                for i, a in enumerate(e.possible_agents)
                if a in e.agents
            }
            o, r, _, _, _ = e.step(u)
            assert rewards[c * n] == next(iter(r.values()))
            if not e.agents:
                o, _ = e.reset()
            single_obs[c] = o


@pytest.mark.parametrize("task", TASK_NAMES)
def test_gym_vector_rows_equal_single_env(task):
    """Row c of FormationVectorEnv == FormationGymEnv reset with seed + c, across autoresets."""
    venv = FormationVectorEnv(task, B, max_steps=MAX_STEPS)
    assert venv.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    singles = [FormationGymEnv(task, max_steps=MAX_STEPS) for _ in range(B)]
    single_obs = [e.reset(seed=SEED + c)[0] for c, e in enumerate(singles)]
    obs, _ = venv.reset(seed=SEED)
    n, d = venv.n_agents, venv.config.dim
    rng = np.random.default_rng(1)
    for _ in range(STEPS):
        np.testing.assert_array_equal(obs, np.stack(single_obs))
        act = _actions(rng, B, n, d).reshape(B, n * d)
        obs, rewards, term, trunc, infos = venv.step(act)
        for c, e in enumerate(singles):
            o, r, te, tr, inf = e.step(act[c])
            assert (rewards[c], term[c], trunc[c]) == (r, te, tr)
            if te or tr:
                assert infos["_final_obs"][c]
                np.testing.assert_array_equal(infos["final_obs"][c], o)
                for key, value in inf.items():
                    assert infos["final_info"][key][c] == value, key
                o, inf = e.reset()
            else:
                assert "final_obs" not in infos or infos["final_obs"][c] is None
            for key, value in inf.items():  # a reset copy reports its new start (SyncVectorEnv)
                assert infos[key][c] == value, key
            single_obs[c] = o


def _collide_next_step(venv, copy: int = 0) -> None:
    """Put agents 0 and 1 (which share a constraint) of one copy 0.06 apart, closing at
    0.3 m/s: after one control period (0.05 s) they are 0.045 < collision_radius apart."""
    sim = venv.engine.sim
    q, qdot = sim.q.copy(), sim.qdot.copy()
    q[copy, 1] = q[copy, 0] + np.array([0.06, 0.0])
    qdot[copy, 1] = qdot[copy, 0] + np.array([-0.3, 0.0])
    sim.set_state(q, qdot)


def test_shared_policy_termination_vs_truncation():
    """A collision terminates (no TimeLimit flag); the time limit truncates (flag set);
    the returned observation is the new episode's first, the old last is terminal_observation."""
    venv = SharedPolicyVecEnv("distance", 2, seed=3, max_steps=5)
    n, d = venv.n_agents, venv.config.dim
    venv.reset()
    zero = np.zeros((venv.num_envs, d), dtype=np.float32)
    _collide_next_step(venv, 0)
    for t in range(5):
        before = venv.engine.sim.q.copy()
        obs, _, dones, infos = venv.step(zero)
        expect = [t == 0, t == 4]  # copy 0 collides in step 1, copy 1 reaches max_steps = 5
        for c in range(2):
            k = c * n
            assert list(dones[k : k + n]) == [expect[c]] * n
            if not expect[c]:
                assert "terminal_observation" not in infos[k]
                continue
            assert venv.engine.steps[c] == 0  # reset in the same step
            assert not np.array_equal(venv.engine.sim.q[c], before[c])
            np.testing.assert_array_equal(obs[k : k + n], venv.engine.last_obs[c])
            for i in range(n):
                assert infos[k + i]["terminal_observation"].shape == (venv.layout.size,)
                assert not np.array_equal(infos[k + i]["terminal_observation"], obs[k + i])
            if c == 0:
                assert infos[k]["TimeLimit.truncated"] is False
                assert infos[k]["min_constraint_distance"] < venv.config.collision_radius
            else:
                assert infos[k]["TimeLimit.truncated"] is True


def test_gym_vector_termination_and_final_info():
    venv = FormationVectorEnv("distance", 2, seed=3, max_steps=40)
    venv.reset()
    _collide_next_step(venv, 0)
    obs, _, term, trunc, infos = venv.step(np.zeros((2, venv.single_action_space.shape[0])))
    assert term.tolist() == [True, False] and not trunc.any()
    assert infos["_final_obs"].tolist() == [True, False]
    assert infos["final_obs"][1] is None
    assert infos["final_obs"][0].shape == venv.single_observation_space.shape
    assert not np.array_equal(infos["final_obs"][0], obs[0])
    fin = infos["final_info"]
    assert fin["_min_constraint_distance"].tolist() == [True, False]
    assert fin["min_constraint_distance"][0] < venv.config.collision_radius
    assert infos["control_effort"][0] == 0.0  # the new episode's start (SyncVectorEnv)
    assert venv.engine.steps.tolist() == [0, 1]


def test_seeding_apis():
    a = SharedPolicyVecEnv("bearing", 2)
    seeds = a.seed(7)
    assert seeds == [7] * a.n_agents + [8] * a.n_agents
    o1 = a.reset()
    a.seed(7)
    np.testing.assert_array_equal(a.reset(), o1)
    assert a.get_attr("n_copies") == [2] * a.num_envs
    assert a.env_method("copy_view", np.zeros((a.num_envs, 1)), indices=[0])[0].shape == (2, 4, 1)
    with pytest.raises(ValueError, match="indices=None"):
        a.set_attr("foo", 1, indices=[0])
    g = make_vector_env("bearing", 2)
    o, _ = g.reset(seed=[7, 8])
    np.testing.assert_array_equal(o.reshape(2, 4, -1), o1.reshape(2, 4, -1))
    o2, _ = g.reset(seed=[None, 8], options={"reset_mask": np.array([False, True])})
    np.testing.assert_array_equal(o2[1], o[1])
    with pytest.raises(ValueError, match="one per copy"):
        g.reset(seed=[1, 2, 3])
    with pytest.warns(UserWarning, match=r"unknown reset options \['bogus'\].*reset_mask"):
        g.reset(options={"bogus": 1})
    with pytest.raises(ValueError, match="actions must have shape"):
        g.step(np.zeros((3, 8)))


def test_baseline_batched_on_vector_env():
    """The passivity controller, built from the vector env, drives every copy at once."""
    # the unclipped law's start transients exceed the default bound: ±100 N holds them
    venv = SharedPolicyVecEnv("distance", 8, seed=0, dt=0.05, max_steps=400, max_force=100.0)
    ctrl = PassivityController(venv)
    assert PassivityController(venv, saturate=True).bounds[1].max() == venv.config.max_force
    obs = venv.reset()
    for _ in range(399):
        u = ctrl.batch(venv.copy_view(obs))
        obs, _, dones, infos = venv.step(u.reshape(venv.num_envs, -1))
        assert not dones.any()
    errors = np.array([infos[c * venv.n_agents]["formation_error"] for c in range(8)])
    assert np.all(errors < 1e-2), errors


def test_ppo_runs_on_shared_policy_vecenv():
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import VecMonitor

    venv = VecMonitor(SharedPolicyVecEnv("distance", 4, seed=0, max_steps=20))
    model = sb3.PPO("MlpPolicy", venv, n_steps=16, batch_size=64, n_epochs=2, seed=0, device="cpu")
    model.learn(total_timesteps=300)
    assert model.num_timesteps >= 300
    assert len(model.ep_info_buffer) > 0  # truncated episodes ended and were counted


# ------------------------------------------------------------------------------------------
# Large formations: O(N + E) kernels, exact shortcuts, sparse rigidity
# ------------------------------------------------------------------------------------------


def _brute_min_distance(q: np.ndarray) -> np.ndarray:
    diff = q[:, :, None, :] - q[:, None, :, :]
    d2 = np.einsum("bijk,bijk->bij", diff, diff)
    n = q.shape[1]
    d2[:, np.arange(n), np.arange(n)] = np.inf
    return np.sqrt(d2.min(axis=(1, 2)))


@pytest.mark.parametrize(("n", "b"), [(6, 3), (40, 3), (40, 8), (300, 3)])
def test_min_distance_is_exact_all_pairs(n, b):
    """Small N: constraint pairs + the other pairs; larger N: a k-d tree per copy (few copies
    or N ≥ 128) or the sort-and-sweep over the batch. All give the brute-force numbers."""
    formation = ring(n)
    sim = FormationSim(formation, np.ones((b, n)), np.zeros((b, n)), np.zeros((b, 2)), 0.05)
    rng = np.random.default_rng(n)
    q = formation.reference_positions + rng.normal(scale=0.4, size=(b, n, 2))
    q[1, 5] = q[1, n // 2] + np.array([1e-3, 0.0])  # a close pair sharing no constraint
    sim.q = q
    np.testing.assert_array_equal(sim.min_distance(), _brute_min_distance(q))
    assert sim.min_distance()[1] == pytest.approx(1e-3)


def test_closest_pair_large_n_matches_dense():
    rng = np.random.default_rng(3)
    pos = rng.uniform(0, 10, size=(500, 2))
    dist, i, j = closest_pair(pos)
    dense = np.sqrt(((pos[:, None] - pos[None]) ** 2).sum(-1))
    np.fill_diagonal(dense, np.inf)
    k = np.unravel_index(np.argmin(dense), dense.shape)
    assert (i, j) == (min(k), max(k)) and dist == dense[k]


def test_make_vec_vector_entry_point():
    import gymnasium as gym

    venv = gym.make_vec(
        "formation_envs/Distance-v0", num_envs=3, vectorization_mode="vector_entry_point"
    )
    assert isinstance(venv.unwrapped, FormationVectorEnv) and venv.num_envs == 3
    obs, _ = venv.reset(seed=5)
    assert obs.shape == (3, venv.unwrapped.single_observation_space.shape[0])


def test_num_copies_and_num_envs_are_distinct():
    """SharedPolicyVecEnv: num_copies = B formation copies, num_envs = B · N SB3 sub-envs."""
    venv = SharedPolicyVecEnv("distance", 3, seed=0, max_steps=5)
    assert venv.num_copies == 3 and venv.num_envs == 3 * venv.n_agents
    assert SharedPolicyVecEnv("distance", num_copies=2).num_copies == 2
    with pytest.warns(DeprecationWarning, match="num_copies"):  # the old keyword still works
        old = SharedPolicyVecEnv("distance", num_envs=2)
    assert old.num_copies == 2 and old.num_envs == 2 * old.n_agents
    with pytest.raises(ValueError, match="num_copies only"):
        SharedPolicyVecEnv("distance", 2, num_envs=2)
    with pytest.raises(ValueError, match="num_copies must be a positive integer"):
        SharedPolicyVecEnv("distance", True)
    g = make_vector_env("distance", num_copies=2)
    assert g.num_copies == g.num_envs == 2
    s = make_vector_env("distance", 2, shared_policy=True)
    assert s.num_copies == 2 and s.num_envs == 2 * s.n_agents


def test_reading_the_state_has_no_side_effect():
    """Reading sim.q / qdot keeps the step cache; the views are read-only; set_state updates."""
    venv = SharedPolicyVecEnv("distance", 2, seed=0, max_steps=5)
    venv.reset()
    sim = venv.engine.sim
    h = sim.hamiltonian()
    memo = sim._memo
    q, qdot = sim.q, sim.qdot
    assert sim._memo is memo  # the cache survived the reads
    with pytest.raises(ValueError, match="read-only"):
        q[0, 0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        sim.masses[0, 0] = 2.0
    sim.set_state(q + 0.0, qdot + venv.config.target_velocity)  # from rest to ξ = 0
    kinetic = 0.5 * venv.n_agents * float(venv.config.target_velocity @ venv.config.target_velocity)
    np.testing.assert_allclose(sim.hamiltonian(), h - kinetic, rtol=1e-12)  # recomputed


def test_config_layout_is_the_engine_layout(task_name):
    venv = SharedPolicyVecEnv(task_name, 1)
    assert venv.config.layout == venv.engine.sim.obs_builder.layout
    assert venv.layout == venv.config.layout


# ------------------------------------------------------------------------------------------
# Issue 12: gymnasium/TorchRL/SB3 conventions (autoreset modes, action scale, statistics)
# ------------------------------------------------------------------------------------------
def _sync(task: str, mode: AutoresetMode, **kw):
    """gymnasium's own SyncVectorEnv over B single gymnasium envs: the reference semantics."""
    from gymnasium.vector import SyncVectorEnv

    return SyncVectorEnv(
        [lambda: FormationGymEnv(task, **kw) for _ in range(B)], autoreset_mode=mode
    )


@pytest.mark.parametrize(
    "task, conditions",
    [(t, None) for t in TASK_NAMES] + [("distance", "noisy"), ("distance", "hard")],
)
@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_autoreset_modes_equal_sync_vector_env(task, conditions, mode):
    """Every step of FormationVectorEnv equals gymnasium's SyncVectorEnv in the same mode
    (observations, rewards, flags and, for SAME_STEP, the final observations), across
    autoresets; with conditions the copies' random streams stay a single env's."""
    kw = {"max_steps": MAX_STEPS, **({"conditions": conditions} if conditions else {})}
    venv = FormationVectorEnv(task, B, autoreset_mode=mode, **kw)
    ref = _sync(task, mode, **kw)
    assert venv.autoreset_mode is mode and venv.metadata["autoreset_mode"] is mode
    obs, _ = venv.reset(seed=SEED)
    want, _ = ref.reset(seed=SEED)
    np.testing.assert_array_equal(obs, want)
    rng = np.random.default_rng(5)
    n, d = venv.n_agents, venv.config.dim
    saw_zero_reward_reset = False
    for _ in range(2 * STEPS):
        act = _actions(rng, B, n, d).reshape(B, n * d).astype(np.float32)
        got = venv.step(act)
        exp = ref.step(act)
        for g, e in zip(got[:4], exp[:4], strict=True):
            np.testing.assert_array_equal(g, e)
        if mode is AutoresetMode.SAME_STEP and exp[4].get("_final_obs", np.zeros(B)).any():
            for c in np.flatnonzero(exp[4]["_final_obs"]):
                np.testing.assert_array_equal(got[4]["final_obs"][c], exp[4]["final_obs"][c])
        saw_zero_reward_reset |= bool(np.any(exp[1] == 0.0))
    if mode is AutoresetMode.NEXT_STEP:
        assert saw_zero_reward_reset  # the reset steps were exercised


def test_next_step_ignores_the_action_of_a_resetting_copy():
    """NEXT_STEP: the step after a done returns the reset observation, reward 0, no flags,
    whatever action that copy was given (NaN included: it is not applied)."""
    venv = FormationVectorEnv("distance", 2, seed=3, autoreset_mode="NextStep", max_steps=2)
    venv.reset()
    zero = np.zeros((2, venv.single_action_space.shape[0]))
    venv.step(zero)
    _, _, _, trunc, _ = venv.step(zero)
    assert trunc.all()
    bad = np.full_like(zero, np.nan)
    obs, rew, term, trunc, _ = venv.step(bad)
    assert (rew == 0).all() and not term.any() and not trunc.any()
    single = FormationGymEnv("distance", max_steps=2)
    single.reset(seed=3)
    single.step(zero[0])
    single.step(zero[0])
    np.testing.assert_array_equal(obs[0], single.reset()[0])


def test_disabled_autoreset_needs_a_masked_reset():
    venv = FormationVectorEnv(
        "distance", 2, seed=0, autoreset_mode=AutoresetMode.DISABLED, max_steps=1
    )
    venv.reset()
    zero = np.zeros((2, venv.single_action_space.shape[0]))
    assert venv.step(zero)[3].all()
    with pytest.raises(ValueError, match=r"copies \[0, 1\] have ended.*reset_mask"):
        venv.step(zero)
    venv.reset(options={"reset_mask": np.array([True, True])})
    venv.step(zero)


def test_bad_autoreset_mode_names_the_argument():
    with pytest.raises(ValueError, match="autoreset_mode must be one of"):
        FormationVectorEnv("distance", 2, autoreset_mode="sometimes")


@pytest.mark.parametrize(
    "wrap",
    [
        lambda v: __import__("gymnasium").wrappers.vector.NormalizeObservation(v),
        lambda v: __import__("gymnasium").wrappers.vector.FlattenObservation(v),
        lambda v: __import__("gymnasium").wrappers.vector.TransformObservation(
            v, lambda o: 2 * o, v.observation_space
        ),
    ],
    ids=["NormalizeObservation", "FlattenObservation", "TransformObservation"],
)
def test_gymnasium_vector_observation_wrappers(wrap):
    """gymnasium's vector observation wrappers accept the NEXT_STEP env and step it through
    autoresets."""
    venv = wrap(FormationVectorEnv("distance", 2, seed=0, autoreset_mode="NextStep", max_steps=3))
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (2, venv.single_observation_space.shape[0])
    for _ in range(8):
        obs, *_ = venv.step(np.zeros(venv.action_space.shape))
        assert np.all(np.isfinite(obs))


def test_make_vec_passes_next_step_and_max_episode_steps():
    import gymnasium as gym

    from formation_envs.config import make_config

    spec_steps = make_config("distance").max_steps  # the registered spec has no limit
    venv = gym.make_vec(
        "formation_envs/Distance-v0",
        num_envs=2,
        vectorization_mode="vector_entry_point",
        autoreset_mode=AutoresetMode.NEXT_STEP,
    )
    assert venv.unwrapped.autoreset_mode is AutoresetMode.NEXT_STEP
    assert venv.unwrapped.config.max_steps == spec_steps
    short = gym.make_vec("formation_envs/Distance-v0", 2, "vector_entry_point", max_episode_steps=5)
    assert short.unwrapped.config.max_steps == 5
    with pytest.raises(ValueError, match="max_episode_steps=400 and max_steps=7 differ"):
        FormationVectorEnv("distance", 2, max_episode_steps=400, max_steps=7)


def test_torchrl_gym_wrapper_accepts_the_vector_env():
    """TorchRL's GymWrapper reads ``autoreset_mode`` (SAME_STEP) and rolls out."""
    pytest.importorskip("torchrl")
    from torchrl.envs import GymWrapper

    env = GymWrapper(FormationVectorEnv("distance", 2, seed=0, max_steps=4))
    td = env.rollout(6, break_when_any_done=False)
    assert tuple(td.batch_size) == (2, 6)
    done = td["next", "done"].squeeze(-1).numpy()
    assert done[:, 3].all() and done.sum() == 2  # the 4-step episodes end once, then go on


def test_unknown_reset_options_warn_the_same_way_in_every_form():
    """One rule for every form: a UserWarning naming the option and the known ones."""
    from formation_envs import distance_v0

    forms = {
        "parallel": lambda o: distance_v0.parallel_env().reset(seed=0, options=o),
        "gym": lambda o: FormationGymEnv("distance").reset(seed=0, options=o),
        "vector": lambda o: FormationVectorEnv("distance", 2).reset(seed=0, options=o),
    }
    for reset in forms.values():
        with pytest.warns(UserWarning, match=r"unknown reset options \['inital_positions'\]"):
            reset({"inital_positions": None})  # typo: a warning with the suggestion
    venv = SharedPolicyVecEnv("distance", 2, seed=0)
    venv.set_options({"inital_positions": None})
    with pytest.warns(UserWarning, match=r"did you mean 'initial_positions'.*known"):
        venv.reset()


@pytest.mark.parametrize(
    "make",
    [
        lambda: FormationParallelEnv("distance", normalize_actions=True),
        lambda: FormationGymEnv("distance", normalize_actions=True),
        lambda: FormationVectorEnv("distance", 2, normalize_actions=True),
        lambda: SharedPolicyVecEnv("distance", 2, normalize_actions=True),
    ],
    ids=["parallel", "gym", "vector", "shared"],
)
def test_normalize_actions_spaces_are_unit_boxes(make):
    env = make()
    space = env.action_space("agent_0") if callable(env.action_space) else env.action_space
    assert float(space.low.min()) == -1.0 and float(space.high.max()) == 1.0


def test_normalized_action_is_the_force_times_max_force():
    """a ∈ [−1, 1]^d applies u = a · max_force: the same trajectory as the force action."""
    mf = 3.0
    unit = SharedPolicyVecEnv("distance", 2, seed=4, max_force=mf, normalize_actions=True)
    force = SharedPolicyVecEnv("distance", 2, seed=4, max_force=mf)
    np.testing.assert_array_equal(unit.reset(), force.reset())
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = rng.uniform(-1, 1, (unit.num_envs, 2)).astype(np.float32)
        o1, r1, *_ = unit.step(a)
        o2, r2, *_ = force.step(a.astype(float) * mf)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(r1, r2)
    with pytest.raises(ValueError, match="exceeds the action space bound ±1.0"):
        unit.step(np.full((unit.num_envs, 2), 1.5, np.float32))


def test_render_fps_follows_dt():
    for dt in (0.05, 0.1, 0.02):
        want = round(1 / dt)
        assert FormationParallelEnv("distance", dt=dt).metadata["render_fps"] == want
        assert FormationGymEnv("distance", dt=dt).metadata["render_fps"] == want
        assert FormationVectorEnv("distance", 2, dt=dt).metadata["render_fps"] == want
        assert SharedPolicyVecEnv("distance", 2, dt=dt).metadata["render_fps"] == want
    assert FormationParallelEnv.metadata["render_fps"] == 20  # the class default untouched


def _formation_returns(task: str, seeds: list[int], steps: int) -> list[float]:
    """Zero-force episode returns of single PettingZoo envs (the independent reference)."""
    out = []
    for s in seeds:
        env = FormationParallelEnv(task, max_steps=steps)
        env.reset(seed=s)
        total = 0.0
        while env.agents:
            zero = {a: np.zeros(2, np.float32) for a in env.agents}
            _, r, *_ = env.step(zero)
            total += r["agent_0"]
        out.append(total)
    return out


def test_episode_statistics_once_per_formation_episode():
    """The "episode" info is on each copy's first sub-env only, with the formation's return;
    SB3's learners log one entry per formation episode."""
    venv = SharedPolicyVecEnv("distance", 2, seed=7, max_steps=5)
    n = venv.n_agents
    venv.reset()
    zero = np.zeros((venv.num_envs, 2), np.float32)
    episodes = []
    for _ in range(10):  # two episodes per copy
        _, _, dones, infos = venv.step(zero)
        for k, info in enumerate(infos):
            if "episode" in info:
                assert k % n == 0 and dones[k]
                episodes.append((k // n, info["episode"]["r"], info["episode"]["l"]))
    assert len(episodes) == 4 and all(length == 5 for _, _, length in episodes)
    # the first episode of copy c is the single env seeded 7 + c
    want = _formation_returns("distance", [7, 8], 5)
    got = [r for c, r, _ in episodes[:2]]
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_sb3_learner_and_evaluate_policy_count_formation_episodes():
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.evaluation import evaluate_policy

    venv = SharedPolicyVecEnv("distance", 2, seed=0, max_steps=8)
    model = sb3.PPO("MlpPolicy", venv, n_steps=16, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=16 * venv.num_envs)
    # 16 steps of 2 copies with 8-step episodes: 4 formation episodes, not 4 · N
    assert len(model.ep_info_buffer) == 4
    n = venv.n_agents
    rewards, lengths = evaluate_policy(
        model, venv, n_eval_episodes=2 * n, return_episode_rewards=True, warn=False
    )
    # n_eval_episodes counts sub-env episodes: 2 formation episodes, each once per agent
    assert len(set(rewards)) == 2 and sorted(rewards) == sorted(sorted(set(rewards)) * n)
    # so evaluate_policy's mean and std (np.mean/np.std of that list) are the formation's
    formation = np.array(sorted(set(rewards)))
    assert np.isclose(np.mean(rewards), formation.mean())
    assert np.isclose(np.std(rewards), formation.std())
    assert all(length == 8 for length in lengths)


def test_shared_policy_video(tmp_path):
    """render_mode="rgb_array": one frame per copy; SB3's VecVideoRecorder writes a video."""
    venv = SharedPolicyVecEnv("distance", 2, seed=0, render_mode="rgb_array", max_steps=4)
    venv.reset()
    images = venv.get_images()
    assert len(images) == venv.num_envs and images[0].ndim == 3
    np.testing.assert_array_equal(images[0], images[venv.n_agents - 1])  # same copy
    assert not np.array_equal(images[0], images[venv.n_agents])  # another copy
    tiled = venv.render()
    assert tiled.ndim == 3 and tiled.size >= 2 * images[0].size
    pytest.importorskip("moviepy")
    from stable_baselines3.common.vec_env import VecVideoRecorder

    rec = VecVideoRecorder(venv, str(tmp_path), lambda step: step == 0, video_length=3)
    rec.reset()
    for _ in range(4):
        rec.step(np.zeros((venv.num_envs, 2), np.float32))
    rec.close()
    assert list(tmp_path.glob("*.mp4"))
    with pytest.raises(ValueError, match="render_mode must be one of"):
        SharedPolicyVecEnv("distance", 2, render_mode="human")


def test_importing_vector_does_not_import_torch_or_sb3():
    import subprocess
    import sys

    code = (
        "import sys, formation_envs.vector as v; "
        "bad = [m for m in ('torch', 'stable_baselines3') if m in sys.modules]; "
        "assert not bad, bad; "
        "assert not hasattr(v, 'SharedPolicyVecEnv'); "  # SB3's class lives in its adapter
        "from formation_envs.sb3 import SharedPolicyVecEnv as cls; "
        "assert 'stable_baselines3' in sys.modules; "
        "from stable_baselines3.common.vec_env import VecEnv; "
        "assert issubclass(cls, VecEnv)"
    )
    env = {**__import__("os").environ, "PYTHONPATH": str(_ROOT)}
    subprocess.run([sys.executable, "-c", code], check=True, cwd=str(_ROOT), env=env)


def test_shared_policy_vecenv_pickles():
    import pickle

    venv = SharedPolicyVecEnv("distance", 2, seed=0)
    venv.reset()
    clone = pickle.loads(pickle.dumps(venv))
    assert type(clone) is SharedPolicyVecEnv
    np.testing.assert_array_equal(clone.positions, venv.positions)


def test_shared_info_dicts_are_separate_per_sub_env():
    """Every sub-env gets its own info dict with its copy's values: writing into one (as SB3's
    wrappers do with terminal observations) changes no other."""
    env = SharedPolicyVecEnv("distance", 3, seed=0)
    env.reset()
    env.step_async(np.zeros((env.num_envs, 2), dtype=np.float32))
    _, _, _, infos = env.step_wait()
    assert len({id(i) for i in infos}) == env.num_envs == 3 * env.n_agents
    h = env.engine.infos()["hamiltonian"]
    for k, info in enumerate(infos):
        assert info["hamiltonian"] == h[k // env.n_agents]
    infos[0]["hamiltonian"] = -1.0
    assert infos[1]["hamiltonian"] == h[0]

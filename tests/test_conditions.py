"""Realistic conditions (formation_envs.conditions): each option changes what it should and
nothing else, everything is seeded by the env's own RNG, and failures keep the API valid."""

from __future__ import annotations

import importlib
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from pettingzoo.test import parallel_api_test

import formation_envs
from baselines.passivity import PassivityController
from formation_envs import displacement_v0, distance_v0, heterogeneous_v0
from formation_envs.conditions import (
    BENCHMARK_CONDITIONS,
    CONDITION_TABLE,
    FAILURE_WINDOW,
    UNSET,
    Conditions,
    Failure,
    resolve_conditions,
)
from formation_envs.config import DEFAULT_MAX_FORCE, make_config, sample_start
from formation_envs.constraints import members as _members
from formation_envs.engine import Engine
from formation_envs.observation import ObservationBuilder
from formation_envs.perturbations import (
    membership,
    ou_coefficients,
    saturate,
)
from formation_envs.seeding import copy_seed

TASK_MODULES = {name: importlib.import_module(m) for name, m in formation_envs.TASK_MODULES.items()}
#: Every condition option explicitly off (from the table; a zero wind is off too).
OFF = {f.name: f.default for f in CONDITION_TABLE} | {"wind": (0.0, 0.0)}
NEIGHBOUR_FIELDS = ("error", "r1", "w1", "r2", "w2")
STATIC_FIELDS = ("mask", "kind", "is_vertex", "target")


def random_actions(env, rng, scale=1.0):
    return {
        a: (scale * rng.uniform(-1, 1, env.action_space(a).shape)).astype(np.float32)
        for a in (env.agents or env.possible_agents)
    }


def open_loop(env, actions, seed=0):
    """Reset with ``seed``, apply a fixed action sequence; stack obs, state, rewards, infos."""
    obs, info = env.reset(seed=seed)
    out = {"obs": [np.stack(list(obs.values()))], "q": [env.positions], "r": [], "info": [info]}
    for act in actions:
        obs, rew, *_, info = env.step({a: act[a] for a in env.agents})
        out["obs"].append(np.stack(list(obs.values())))
        out["q"].append(env.positions)
        out["r"].append(list(rew.values()))
        out["info"].append(info)
    return out


def closed_loop(env, steps, seed=0):
    ctl = PassivityController(env, saturate=True)
    obs, _ = env.reset(seed=seed)
    trace = []
    for _ in range(steps):
        if not env.agents:
            break
        obs, rew, term, trunc, info = env.step(ctl(obs))
        trace.append((obs, rew, term, trunc, info, env.positions))
    return trace


def assert_same(a, b):
    """Exact equality of nested dicts/lists/arrays (bit for bit)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, list | tuple):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    else:
        np.testing.assert_array_equal(a, b)


# ------------------------------------------------------------------------------ validation
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(conditions="hardd"), "unknown conditions 'hardd'"),
        (dict(conditions={"force_limt": 1.0}), "unknown conditions fields"),
        (dict(conditions=3), "conditions must be"),
        (dict(force_limit=0.0), "force_limit must be a finite number > 0"),
        (dict(force_limit=500.0), "exceeds max_force"),
        (dict(force_limit=1.0, force_limit_kind="ball"), "force_limit_kind"),
        (dict(mass_range=(2.0, 1.0)), "low ≤ high"),
        (dict(mass_range=(0.0, 1.0)), "mass factors"),
        (dict(mass_range=1.0), "pair"),
        (dict(friction_range=(-0.5, 0.1)), "negative"),
        (dict(obs_noise_std=-0.1), "obs_noise_std"),
        (dict(obs_noise_std="big"), "obs_noise_std must be a number"),
        (dict(wind=(1.0, 2.0, 3.0, 4.0)), "wind"),
        (dict(wind=(1.0, np.nan)), "wind"),
        (dict(gust_tau=0.0), "gust_tau"),
        (dict(delay_steps=1.5), "delay_steps"),
        (dict(delay_steps=-1), "delay_steps"),
        (dict(failure=dict(agent=1, when=2.0)), "unknown failure keys"),
        (dict(failure=dict(mode="vanished")), "failure mode"),
        (dict(failure=dict(agent=7)), "out of range"),
        (dict(failure=dict(agent=True)), "agent index"),
        (dict(failure=dict(time=1e6)), "not before the episode ends"),
        (dict(failure="agent 1"), "failure must be"),
    ],
)
def test_bad_options_raise_clear_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        distance_v0.parallel_env(**kwargs)


def test_wind_with_three_dims_rejected_in_the_plane():
    with pytest.raises(ValueError, match="R\\^2"):
        make_config("distance", wind=(0.1, 0.0, 0.2))


def test_benchmark_bundles_and_overrides():
    assert {"nominal", "saturated", "mismatch", "noisy", "hard"} <= set(BENCHMARK_CONDITIONS)
    assert BENCHMARK_CONDITIONS["nominal"].is_nominal
    hard = BENCHMARK_CONDITIONS["hard"]
    flags = ("saturates", "mismatched", "noisy", "disturbed", "delayed", "fails")
    assert all(getattr(hard, f) for f in flags), "hard has every option on"
    for name, cond in BENCHMARK_CONDITIONS.items():
        if name not in ("nominal", "hard"):
            assert sum(getattr(cond, f) for f in flags) == 1, name
    env = distance_v0.parallel_env(conditions="hard", delay_steps=0, force_limit=None)
    c = env.unwrapped.config.conditions
    assert not c.delayed and not c.saturates and c.noisy and c.fails and c.mismatched
    assert env.unwrapped.config.max_force == DEFAULT_MAX_FORCE
    assert resolve_conditions("noisy", obs_noise_std=UNSET) is BENCHMARK_CONDITIONS["noisy"]
    assert resolve_conditions({"delay_steps": 3}).delay_steps == 3
    assert Conditions(failure={"agent": 2}).failure == Failure(agent=2)


@pytest.mark.parametrize("name", list(BENCHMARK_CONDITIONS))
def test_every_bundle_builds_on_every_task_and_the_gym_view(name):
    for module in TASK_MODULES.values():
        env = module.parallel_env(conditions=name)
        assert env.unwrapped.config.conditions == BENCHMARK_CONDITIONS[name]
    genv = gymnasium.make("formation_envs/Bearing-v0", conditions=name)
    assert genv.unwrapped.config.conditions == BENCHMARK_CONDITIONS[name]


# ------------------------------------------------------------------------------ all off
@pytest.mark.parametrize("task", ["displacement", "heterogeneous"])
def test_all_options_off_reproduce_the_nominal_env_bit_for_bit(task, rng):
    module = TASK_MODULES[task]
    envs = [
        module.parallel_env(max_steps=15),
        module.parallel_env(max_steps=15, conditions="nominal"),
        module.parallel_env(max_steps=15, **OFF),
    ]
    for env in envs:
        assert env.engine.perturb is None
        assert env.unwrapped.config.conditions.is_nominal
    actions = [random_actions(envs[0], rng, 5.0) for _ in range(14)]
    runs = []
    for env in envs:
        first = open_loop(env, actions, seed=3)
        second = open_loop(env, actions, seed=None)  # the RNG stream continues identically
        runs.append((first, second))
    assert_same(runs[0], runs[1])
    assert_same(runs[0], runs[2])


def test_all_options_off_gym_view_matches(rng):
    a = gymnasium.make("formation_envs/Angle-v0", max_steps=10)
    b = gymnasium.make("formation_envs/Angle-v0", max_steps=10, conditions="nominal", **OFF)
    oa, ia = a.reset(seed=5)
    ob, ib = b.reset(seed=5)
    assert_same((oa, ia), (ob, ib))
    for _ in range(9):
        act = rng.uniform(-3, 3, a.action_space.shape).astype(np.float32)
        assert_same(a.step(act), b.step(act))


# ------------------------------------------------------------------------------ saturation
def test_norm_saturation_bounds_every_applied_force_and_nothing_else(rng):
    limit = 0.8
    sat = displacement_v0.parallel_env(max_steps=40, force_limit=limit)
    nom = displacement_v0.parallel_env(max_steps=40)
    space = sat.action_space("agent_0")
    assert np.all(space.high == np.float32(limit)) and np.all(space.low == np.float32(-limit))
    assert sat.unwrapped.config.max_force == limit
    obs, _ = sat.reset(seed=1)
    nom.reset(seed=1)
    hit = 0
    for _ in range(39):
        act = random_actions(sat, rng, limit)
        _, _, _, _, info = sat.step(act)
        applied = sat.engine.applied_force[0]
        assert np.all(np.linalg.norm(applied, axis=1) <= limit * (1 + 1e-12))
        # the plant sees exactly the saturated force: the nominal env given it agrees
        u = np.stack([act[a] for a in sat.agents]).astype(float)
        expected, flags = saturate(u, limit, "norm")
        np.testing.assert_allclose(applied, expected, rtol=0, atol=0)
        nom.step({a: expected[i] for i, a in enumerate(nom.agents)})
        np.testing.assert_allclose(sat.positions, nom.positions, rtol=1e-13, atol=1e-13)
        for i, a in enumerate(sat.agents):
            assert info[a]["saturated"] == bool(flags[i])
            np.testing.assert_array_equal(info[a]["applied_force"], applied[i])
        assert info["agent_0"]["saturation"] == pytest.approx(flags.mean())
        assert info["agent_0"]["control_effort"] == pytest.approx(np.sum(applied**2))
        hit += flags.sum()
    assert hit > 0, "random actions in the box must hit the norm bound sometimes"
    with pytest.raises(ValueError, match="exceeds the action space"):
        sat.step({a: np.full(2, 2 * limit, np.float32) for a in sat.agents})


def test_box_saturation_is_the_action_space_bound(rng):
    env = distance_v0.parallel_env(max_steps=10, force_limit=1.5, force_limit_kind="box")
    assert env.action_space("agent_1").high[0] == np.float32(1.5)
    env.reset(seed=0)
    act = {a: np.array([1.5, -0.3], np.float32) for a in env.agents}
    _, _, _, _, info = env.step(act)
    np.testing.assert_array_equal(
        env.engine.applied_force[0], np.tile(np.float32([1.5, -0.3]), (4, 1))
    )
    assert all(info[a]["saturated"] for a in env.agents)
    g = gymnasium.make("formation_envs/Distance-v0", force_limit=1.5, force_limit_kind="box")
    assert np.all(g.action_space.high == np.float32(1.5))


# ------------------------------------------------------------------------------ mismatch
def test_mismatch_changes_the_plant_not_the_controllers_nominal_parameters(rng):
    env = heterogeneous_v0.parallel_env(
        max_steps=20,
        masses=[1.0, 2.0, 1.0, 0.5],
        friction=0.1,
        mass_range=(0.5, 2.0),
        friction_range=(0.0, 0.3),
    )
    cfg = env.unwrapped.config
    ctl = PassivityController(env)
    drawn = []
    for seed in (0, 1, 0):
        env.reset(seed=seed)
        m, c = env.sim.masses[0].copy(), env.sim.friction[0].copy()
        assert np.all((m >= 0.5 * cfg.masses) & (m <= 2.0 * cfg.masses))
        assert np.all((c >= 0.1) & (c <= 0.4))
        drawn.append((m, c))
    np.testing.assert_array_equal(drawn[0][0], drawn[2][0])  # seeded
    assert not np.allclose(drawn[0][0], drawn[1][0])  # redrawn per episode
    np.testing.assert_array_equal(cfg.masses, [1.0, 2.0, 1.0, 0.5])  # nominal, as told
    np.testing.assert_array_equal(cfg.friction, 0.1)
    np.testing.assert_array_equal(ctl.friction, cfg.friction)
    # the perturbed env is the nominal env whose plant has the drawn values; same random start
    actions = [random_actions(env, rng, 3.0) for _ in range(19)]
    run = open_loop(env, actions, seed=4)
    m, c = env.sim.masses[0].copy(), env.sim.friction[0].copy()
    twin = heterogeneous_v0.parallel_env(max_steps=20, masses=m, friction=c)
    ref = open_loop(twin, actions, seed=4)
    np.testing.assert_array_equal(run["q"][0], ref["q"][0])
    np.testing.assert_allclose(np.stack(run["q"]), np.stack(ref["q"]), rtol=0, atol=1e-12)
    nominal = open_loop(
        heterogeneous_v0.parallel_env(max_steps=20, masses=cfg.masses, friction=0.1),
        actions,
        seed=4,
    )
    assert np.max(np.abs(np.stack(run["q"]) - np.stack(nominal["q"]))) > 1e-3


# ------------------------------------------------------------------------------ noise
def test_noise_enters_observations_not_the_true_state(rng):
    sigma = 0.05
    noisy = heterogeneous_v0.parallel_env(max_steps=200, obs_noise_std=sigma)
    clean = heterogeneous_v0.parallel_env(max_steps=200)
    actions = [random_actions(noisy, rng) for _ in range(199)]
    a, b = open_loop(noisy, actions, seed=2), open_loop(clean, actions, seed=2)
    assert_same(a["q"], b["q"])  # the true trajectory is untouched
    assert_same(a["r"], b["r"])  # so are the rewards (computed from the true state)
    lay = noisy.unwrapped.layout
    fa, fb = lay.unpack(np.stack(a["obs"])), lay.unpack(np.stack(b["obs"]))
    for name in STATIC_FIELDS:
        np.testing.assert_array_equal(fa[name], fb[name])
    mask = fb["mask"][..., 0] > 0
    for name in ("r1", "w1", "velocity_error"):
        diff = (fa[name] - fb[name])[mask] if name != "velocity_error" else fa[name] - fb[name]
        assert abs(np.std(diff) / sigma - 1) < 0.05, name
        assert abs(np.mean(diff)) < 0.01
    # the error field is recomputed from the noisy measurements (displacement-free task:
    # check the distance slots: error = |r1|² − d*²)
    dist = mask & (np.argmax(fa["kind"], -1) == 1)
    r1 = fa["r1"][dist].astype(float)
    np.testing.assert_allclose(
        fa["error"][dist][:, 0], np.sum(r1**2, -1) - fa["target"][dist][:, 0] ** 2, atol=1e-5
    )
    # a pair measured once per step: agent 0's slots about agent 1 share the same noisy r
    inc = noisy.engine.sim.obs_builder.inc
    rows = np.flatnonzero((inc.agent == 0) & (inc.other1 == 1))
    assert len(rows) > 1
    r1_rows = fa["r1"][:, 0][:, inc.slot[rows]]
    np.testing.assert_array_equal(r1_rows[:, 0], r1_rows[:, 1])


# ------------------------------------------------------------------------------ disturbance
@pytest.mark.parametrize("friction", [0.0, 0.4])
def test_constant_wind_on_a_free_particle_matches_the_exact_solution(friction):
    wind, m, dt, k = np.array([0.3, -0.2]), 2.0, 0.05, 37
    env = displacement_v0.parallel_env(wind=wind, masses=m, friction=friction, dt=dt, max_steps=50)
    env.reset(seed=0)
    q0 = env.positions
    for _ in range(k):
        env.step({a: np.zeros(2, np.float32) for a in env.agents})  # no control: free particles
    t = k * dt
    if friction == 0.0:
        q, v = q0 + 0.5 * wind / m * t**2, wind / m * t
    else:  # m q̈ = −c q̇ + w, q̇(0) = 0
        a = friction / m
        v = wind / friction * (1 - np.exp(-a * t))
        q = q0 + wind / friction * (t - (1 - np.exp(-a * t)) / a)
    np.testing.assert_allclose(env.positions, np.broadcast_to(q, q0.shape), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(env.velocities, np.broadcast_to(v, q0.shape), rtol=1e-12, atol=1e-13)


def test_gusts_are_an_ornstein_uhlenbeck_process_with_the_documented_statistics():
    std, tau, dt, b = 0.4, 0.5, 0.05, 300
    cfg = make_config("distance", gust_std=std, gust_tau=tau, dt=dt, max_steps=1000)
    eng = Engine(cfg, b)
    for k in range(b):
        eng.seed(k, k)
    eng.reset()
    samples = []
    for _ in range(60):
        eng.step(np.zeros((b, 4, 2)))
        samples.append(eng.perturb.gust.copy())
    g = np.stack(samples)  # (T, B, N, d)
    assert abs(np.std(g) / std - 1) < 0.03
    a, _ = ou_coefficients(dt, tau, std)
    lag1 = np.mean(g[1:] * g[:-1]) / np.mean(g[:-1] ** 2)
    assert abs(lag1 - a) < 0.02
    # the plant sees it: disturbance = wind + gust of the step
    np.testing.assert_array_equal(eng.perturb.disturbance, eng.perturb.gust)


# ------------------------------------------------------------------------------ delay
@pytest.mark.parametrize("k", [1, 3])
def test_delay_observes_neighbours_k_steps_ago_and_own_velocity_now(k, rng):
    env = heterogeneous_v0.parallel_env(max_steps=30, delay_steps=k)
    builder = ObservationBuilder(env.unwrapped.config.formation)
    lay = env.unwrapped.layout
    obs, _ = env.reset(seed=1)
    states, observed = [(env.positions, env.velocities)], [np.stack(list(obs.values()))]
    for _ in range(25):
        obs, *_ = env.step(random_actions(env, rng, 0.5))
        states.append((env.positions, env.velocities))
        observed.append(np.stack(list(obs.values())))
    v = env.unwrapped.config.target_velocity[None]
    for t in range(len(states)):
        old_q, old_v = states[max(t - k, 0)]
        now_q, now_v = states[t]
        past = lay.unpack(builder.build(old_q[None], old_v[None], v)[0].astype(np.float32))
        now = lay.unpack(builder.build(now_q[None], now_v[None], v)[0].astype(np.float32))
        got = lay.unpack(observed[t])
        for name in NEIGHBOUR_FIELDS + STATIC_FIELDS:
            np.testing.assert_array_equal(got[name], past[name])
        np.testing.assert_array_equal(got["velocity_error"], now["velocity_error"])


# ------------------------------------------------------------------------------ seeding
@pytest.mark.parametrize("name", [n for n in BENCHMARK_CONDITIONS if n != "nominal"])
def test_seeded_episodes_are_reproducible_under_every_condition(name):
    runs = []
    for _ in range(2):
        env = distance_v0.parallel_env(conditions=name, max_steps=60)
        runs.append([closed_loop(env, 60, seed=11), closed_loop(env, 60, seed=None)])
    assert_same(runs[0], runs[1])
    other = closed_loop(distance_v0.parallel_env(conditions=name, max_steps=60), 60, seed=12)
    assert not np.array_equal(runs[0][0][-1][-1], other[-1][-1])


def test_global_numpy_rng_is_never_used():
    np.random.seed(0)  # noqa: NPY002 - the legacy global RNG is what must stay untouched
    before = np.random.get_state()[1].copy()  # noqa: NPY002
    closed_loop(distance_v0.parallel_env(conditions="hard", max_steps=40), 40, seed=0)
    np.testing.assert_array_equal(np.random.get_state()[1], before)  # noqa: NPY002


def test_gym_view_seeded_under_hard():
    outs = []
    for _ in range(2):
        env = gymnasium.make("formation_envs/Heterogeneous-v0", conditions="hard", max_steps=30)
        obs, _ = env.reset(seed=7)
        trace = [obs]
        for _ in range(29):
            obs, r, term, trunc, info = env.step(np.full(env.action_space.shape, 0.3, np.float32))
            trace.append((obs, r, info))
        outs.append(trace)
    assert_same(outs[0], outs[1])


def test_batched_engine_copies_equal_single_envs_under_hard(rng):
    cfg = make_config("bearing", conditions="hard", max_steps=40)
    batch = Engine(cfg, 3)
    singles = [Engine(cfg, 1) for _ in range(3)]
    for c in range(3):
        batch.seed(100 + c, c)
        singles[c].seed(100 + c, 0)
    ob = batch.reset()
    os_ = [s.reset()[0] for s in singles]
    np.testing.assert_array_equal(ob, np.stack(os_))
    for _ in range(39):
        force = rng.uniform(-2, 2, (3, 4, 2))
        rb = batch.step(force)
        for c, s in enumerate(singles):
            rs = s.step(force[c : c + 1])
            np.testing.assert_array_equal(rb.observations[c], rs.observations[0])
            np.testing.assert_array_equal(batch.sim.q[c], s.sim.q[0])
            for key, val in rb.infos.items():
                np.testing.assert_array_equal(val[c], rs.infos[key][0])


def _reset_draws(cfg, rng):
    """The documented reset draws of one copy after its start, on a fresh generator
    (docs/conditions.md, "Seeding"): masses, friction, failure agent and time, and the stream
    key only when gusts or noise are on. Returns the key (or None)."""
    cond, n = cfg.conditions, cfg.n_agents
    sample_start(cfg, rng)
    if cond.mass_range is not None:
        rng.uniform(*cond.mass_range, size=n)
    if cond.friction_range is not None:
        rng.uniform(*cond.friction_range, size=n)
    if cond.fails:
        rng.integers(n)
        rng.uniform(*FAILURE_WINDOW)
    if cond.gust_std > 0 or cond.noisy:
        return rng.integers(0, 2**64, dtype=np.uint64)
    return None


@pytest.mark.parametrize("name", [n for n in BENCHMARK_CONDITIONS if n != "nominal"])
def test_a_stream_key_is_drawn_only_when_gusts_or_noise_are_on(name):
    """After a reset each copy's generator stands where the documented draws leave it: the
    bundles without gusts or noise draw no key (their draws are those from before the
    counter-based stream), and steps draw nothing from it."""
    cfg = make_config("distance", conditions=name, max_steps=20)
    eng = Engine(cfg, 2)
    for c in range(2):
        eng.seed(40 + c, c)
    eng.reset()
    for _ in range(5):
        eng.step(np.zeros((2, cfg.n_agents, cfg.dim)))
    for c in range(2):
        ref = np.random.default_rng(40 + c)
        key = _reset_draws(cfg, ref)
        assert eng.rngs[c].bit_generator.state == ref.bit_generator.state
        if key is not None:
            assert eng.perturb._keys[c] == key


def test_every_copy_and_every_episode_gets_its_own_stream_key(rng):
    """Copies seeded alike but for the copy index, and successive episodes of one copy, get
    distinct keys and so distinct noise; reseeding repeats the key."""
    cfg = make_config("distance", conditions="hard", max_steps=20)
    eng = Engine(cfg, 8)
    for c in range(8):
        eng.seed(copy_seed(5, c), c)
    eng.reset()
    first = eng.perturb._keys.copy()
    noise = eng.perturb._noise.copy()
    assert len(set(first.tolist())) == 8
    assert len({row.tobytes() for row in noise}) == 8
    eng.reset(indices=np.array([3]))  # a new episode of copy 3, no reseed: a new key
    assert eng.perturb._keys[3] != first[3]
    np.testing.assert_array_equal(np.delete(eng.perturb._keys, 3), np.delete(first, 3))
    eng.seed(copy_seed(5, 3), 3)
    eng.reset(indices=np.array([3]))
    assert eng.perturb._keys[3] == first[3]
    np.testing.assert_array_equal(eng.perturb._noise[3], noise[3])


# ------------------------------------------------------------------------------ failure
def test_failure_timing_masks_and_zero_force(rng):
    t_fail, dt = 0.42, 0.05
    k_fail = int(np.ceil(t_fail / dt))
    env = heterogeneous_v0.parallel_env(max_steps=30, failure=dict(agent=2, time=t_fail))
    nom = heterogeneous_v0.parallel_env(max_steps=30)
    lay = env.unwrapped.layout
    inc = env.engine.sim.obs_builder.inc
    involves_2 = membership(env.unwrapped.config.formation)[:, 2]
    obs, _ = env.reset(seed=0)
    nobs, _ = nom.reset(seed=0)
    for step in range(1, 29):
        act = random_actions(env, rng, 2.0)
        obs, _, term, _, info = env.step(act)
        nobs, *_ = nom.step(act)
        failed = step >= k_fail
        assert env.agents == nom.possible_agents  # inert: the agent stays
        assert info["agent_2"]["failed"] == failed
        assert info["agent_0"]["failed_agent"] == (2.0 if failed else -1.0)
        if step <= k_fail:  # the force of step k_fail − 1 was still applied
            np.testing.assert_array_equal(env.positions, nom.positions)
        if step < k_fail:
            assert_same(obs, nobs)
        if step > k_fail:  # the step that started at t ≥ t_fail applied no force
            np.testing.assert_array_equal(env.engine.applied_force[0, 2], 0.0)
        if failed:  # H^cl and the error of what survives, from an independent sub-formation
            sub = env.unwrapped.config.formation.without_agents([2])
            keep = [0, 1, 3]
            q, v = env.positions[keep][None], env.velocities[keep]
            xi = v - env.unwrapped.config.target_velocity
            h = 0.5 * np.sum(env.sim.masses[0, keep] * np.sum(xi**2, axis=1)) + sub.energy(q)
            assert info["agent_0"]["hamiltonian"] == pytest.approx(h[0], rel=1e-12)
            assert info["agent_0"]["formation_error"] == pytest.approx(sub.max_error(q)[0])
            slot_mask = lay.unpack(np.stack(list(obs.values())))["mask"][..., 0]
            expect = np.zeros_like(slot_mask)
            expect[inc.agent, inc.slot] = ~involves_2[inc.constraint]
            np.testing.assert_array_equal(slot_mask, expect)
        assert not any(term.values())


@pytest.mark.parametrize("mode", ["inert", "removed"])
def test_parallel_api_across_a_failure(mode):
    env = distance_v0.parallel_env(max_steps=40, failure=dict(agent=None, time=0.5, mode=mode))
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="ignoring unknown reset options")
        parallel_api_test(env, num_cycles=60)


@pytest.mark.parametrize("mode", ["inert", "removed"])
@pytest.mark.parametrize("time", [0.0, 0.3])
def test_episode_across_a_failure_keeps_a_valid_api(mode, time, rng):
    env = displacement_v0.parallel_env(max_steps=30, failure=dict(agent=1, time=time, mode=mode))
    obs, infos = env.reset(seed=0)
    k_fail = int(np.ceil(time / env.unwrapped.config.dt))
    gone = mode == "removed"
    expect = [a for a in env.possible_agents if not (gone and k_fail == 0 and a == "agent_1")]
    assert env.agents == expect and set(obs) == set(infos) == set(expect)
    step = 0
    while env.agents:
        live = list(env.agents)
        obs, rew, term, trunc, info = env.step(random_actions(env, rng))
        step += 1
        for d in (obs, rew, term, trunc, info):
            assert set(d) == set(live)
        for a, o in obs.items():
            assert env.observation_space(a).contains(o) and np.all(np.isfinite(o))
        assert all(np.isfinite(v) for i in info.values() for v in i.values() if np.isscalar(v))
        if gone and step == k_fail:
            assert term["agent_1"] and not term["agent_0"]
            np.testing.assert_array_equal(obs["agent_1"], 0.0)
        if env.agents:
            removed = gone and step >= k_fail
            assert ("agent_1" in env.agents) != removed
    assert trunc["agent_0"] and step == 30
    env.reset(seed=0)
    for _ in range(k_fail):
        env.step(random_actions(env, rng))
    everyone = {a: np.ones(2, np.float32) for a in env.possible_agents}
    # an inert agent still acts, a removed one may still be named (MPE2): its force is ignored
    env.step(everyone)
    np.testing.assert_array_equal(env.engine.applied_force[0, 1], 0.0)


@pytest.mark.parametrize("mode", ["inert", "removed"])
def test_gym_view_across_a_failure(mode):
    env = gymnasium.make(
        "formation_envs/Angle-v0", max_steps=20, failure=dict(agent=3, time=0.2, mode=mode)
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gym_check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    for _ in range(19):
        obs, r, term, trunc, info = env.step(np.ones(env.action_space.shape, np.float32))
    assert not info["alive"][3] and info["alive"][:3].all()
    np.testing.assert_array_equal(info["applied_force"][3], 0.0)  # its actions are ignored
    size = env.unwrapped.layout.size
    assert np.all(np.isfinite(obs))
    if mode == "removed":
        np.testing.assert_array_equal(obs[3 * size : 4 * size], 0.0)


def test_ring_keeps_its_shape_when_an_agent_fails_the_line_splits():
    """Fail agent 2 (index 1) from the paper's start: the ring's remaining path 1–4–3 holds
    every relative displacement; the line keeps only edge 3–4, and agent 1 is cut off."""
    results = {}
    for preset in ("paper", "paper_line"):
        env = displacement_v0.parallel_env(
            preset=preset, max_steps=300, failure=dict(agent=1, time=0.0, mode="removed")
        )
        ctl = PassivityController(env)
        obs, _ = env.reset(seed=0)
        while env.agents:
            obs, _, _, _, info = env.step(ctl(obs))
        ref = env.unwrapped.config.formation.reference_positions
        q = env.positions
        split = np.linalg.norm((q[2] - q[0]) - (ref[2] - ref[0]))  # z_{1→3} error
        results[preset] = (info["agent_0"]["formation_error"], split)
        report = env.unwrapped.config.formation.without_agents([1]).rigidity()
        assert report.is_rigid == (preset == "paper"), report
    ring_err, ring_split = results["paper"]
    line_err, line_split = results["paper_line"]
    assert ring_err < 1e-4 and ring_split < 1e-4
    assert line_err < 1e-4  # the surviving edge converges ...
    # ... but the two parts drift: with equal masses each part's centroid moves as without
    # formation forces, so z_{1→3} ends at (1, 1.5) instead of (0, 2): error √1.25
    assert line_split == pytest.approx(np.sqrt(1.25), abs=1e-4)


def test_without_agents_without_constraints_is_none():
    f = make_config("angle").formation
    assert f.without_agents([0]) is None  # every angle has agent 1 (index 0)


# ------------------------------------------------------------------------------ one table
def test_conditions_fields_come_from_the_table():
    from dataclasses import fields as dc_fields

    assert [f.name for f in dc_fields(Conditions)] == [f.name for f in CONDITION_TABLE]
    nominal = Conditions()
    for f in CONDITION_TABLE:
        assert getattr(nominal, f.name) == f.default, f.name
    assert nominal.is_nominal and Conditions(**OFF).is_nominal


def test_every_condition_is_a_documented_keyword_of_every_task():
    """help(<task>_v0.parallel_env) lists every option with its doc; make_config's signature
    names each one; docs/conditions.md has a row for each."""
    import inspect
    from pathlib import Path

    sig = inspect.signature(make_config)
    page = (Path(__file__).resolve().parents[1] / "docs" / "conditions.md").read_text()
    for f in CONDITION_TABLE:
        assert sig.parameters[f.name].default is UNSET, f.name
        assert f"`{f.name}`" in page, f.name
        for module in TASK_MODULES.values():
            doc = " ".join(module.parallel_env.__doc__.split())
            assert f"``{f.name}``: {' '.join(f.doc.split())}" in doc, (module.__name__, f.name)


@pytest.mark.parametrize("name", [f.name for f in CONDITION_TABLE])
def test_every_condition_keyword_is_validated_and_named(name):
    """A nonsense value for any option is the package's ConfigError naming that option."""
    with pytest.raises(formation_envs.ConfigError, match=f"^{name} "):
        distance_v0.parallel_env(**{name: object()})


def test_unknown_names_suggest_the_closest():
    with pytest.raises(formation_envs.UnknownNameError, match="did you mean 'hard'"):
        distance_v0.parallel_env(conditions="hardd")
    with pytest.raises(formation_envs.UnknownNameError, match="did you mean 'gust_std'"):
        resolve_conditions({"gust_sd": 0.1})
    with pytest.raises(formation_envs.UnknownNameError, match="did you mean 'time'"):
        distance_v0.parallel_env(failure=dict(tme=1.0))


def test_without_agents_renumbers_what_survives():
    f = make_config("heterogeneous").formation
    sub = f.without_agents([1])
    keep = [0, 2, 3]
    gone = [c for c in f.constraints if 1 in _members(c)]
    assert len(sub.constraints) == len(f.constraints) - len(gone)
    np.testing.assert_array_equal(sub.reference_positions, f.reference_positions[keep])
    q = f.reference_positions + np.random.default_rng(0).normal(scale=0.1, size=(4, 2))
    kept = [i for i, c in enumerate(f.constraints) if 1 not in _members(c)]
    np.testing.assert_allclose(sub.constraint_errors(q[keep])[0], f.constraint_errors(q)[0, kept])
    with pytest.raises(ValueError, match="out of range"):
        f.without_agents([4])


def _reference_observe(pert, sim, steps):
    """Perturbed observations the direct way: ObservationBuilder.build from the noisy (delayed)
    relative measurements, then the own-ξ noise, then the failure mask on whole slots."""
    cond, builder = pert.cond, pert.builder
    lay, inc = builder.layout, builder.inc
    bsz, n, d, p = sim.q.shape[0], pert.n, pert.d, pert.n_pairs
    r1, w1, r2, w2 = builder.relative(*pert.measured_state(sim))
    if cond.noisy:
        s = cond.obs_noise_std
        pn = pert._noise[:, : 2 * p * d].reshape(bsz, 2, p, d)
        pn = np.concatenate([pn, np.zeros((bsz, 2, 1, d))], axis=2)  # row P: no measurement
        r1, w1 = r1 + s * pn[:, 0, pert._pair1], w1 + s * pn[:, 1, pert._pair1]
        r2, w2 = r2 + s * pn[:, 0, pert._pair2], w2 + s * pn[:, 1, pert._pair2]
    obs = builder.build(sim.q, sim.qdot, sim.target_velocity, relative=(r1, w1, r2, w2))
    if cond.noisy:
        own = pert._noise[:, 2 * p * d :].reshape(bsz, n, d)
        obs[..., lay.velocity_error] += cond.obs_noise_std * own
    failed = pert.failed(steps) if cond.fails else np.zeros((bsz, n), dtype=bool)
    if failed.any():
        slots = obs[..., lay.slots].reshape(bsz, n, lay.max_degree, lay.slot_size)
        slots[:, inc.agent, inc.slot] *= pert.active(failed)[:, inc.constraint, None]
        obs[..., lay.slots] = slots.reshape(bsz, n, -1)
        if cond.failure.mode == "removed":
            obs[failed] = 0.0
    return obs


@pytest.mark.parametrize("task", sorted(TASK_MODULES))
@pytest.mark.parametrize(
    "conditions",
    [
        "hard",
        "noisy",
        "delayed",
        {"failure": {"mode": "removed"}, "obs_noise_std": 0.05},
    ],
    ids=["hard", "noisy", "delayed", "removed-noisy"],
)
def test_perturbed_observations_equal_the_direct_build_bit_for_bit(task, conditions):
    """The engine's perturbed observations (built from tables made once) are, bit for bit, the
    direct build of :func:`_reference_observe`, before and after the failure."""
    kw = conditions if isinstance(conditions, dict) else {"conditions": conditions}
    cfg = make_config(task, max_steps=8, **kw)
    eng = Engine(cfg, 3)
    for c in range(3):
        eng.seed(10 + c, c)
    eng.reset()
    rng = np.random.default_rng(1)
    for _ in range(7):
        force = rng.uniform(-1, 1, (3, cfg.n_agents, cfg.dim)) * cfg.action_bound
        obs = eng.step(force).observations
        want = _reference_observe(eng.perturb, eng.sim, eng.steps)
        assert obs.tobytes() == want.astype(np.float32).tobytes()
        got = eng.perturb.observe(eng.sim, eng.steps)
        assert got.dtype == want.dtype and got.tobytes() == want.tobytes()

"""The paper's controllers (baselines/passivity.py) against independent references.

* locality: agent i's action depends on its neighbourhood only;
* the force equals −∇(formation energy) − damping with both terms from finite differences of
  ``Formation.energy`` / ``Formation.errors`` (never the controller's or the kernels' Jacobians);
* the env's closed loop agrees with a DOP853 solution (tol 1e-10) of the continuous closed loop
  built from the global state, with an error first order in the control period;
* every paper example converges below 1e-2 within its horizon with H^cl non-increasing;
* beyond the paper: 10-agent Delaunay distance, 20-agent ring, 3-D formations, plant friction.
"""

from __future__ import annotations

import importlib

import numpy as np
import pytest
from passivity_reference import FORCE_TERMS
from scipy.spatial import Delaunay

from baselines import Gains, PassivityController, formation_force, velocity_force
from baselines.analysis import env_vs_ode
from baselines.metrics import H_RTOL, episode_metrics
from baselines.paper import EXAMPLES, printed_distance_constraints
from baselines.reference import closed_loop_force
from baselines.rollout import rollout
from formation_envs import Bearing, Displacement, Distance, Formation
from formation_envs.config import make_config
from formation_envs.constraints import members
from formation_envs.engine import Engine
from formation_envs.tasks import TASKS

EXAMPLE_IDS = [e.key for e in EXAMPLES]


def _env(task: str, **kwargs):
    return importlib.import_module(f"formation_envs.{task}_v0").parallel_env(**kwargs)


def _paper_env(key: str, **kwargs):
    ex = next(e for e in EXAMPLES if e.key == key)
    return _env(ex.task, preset=ex.preset, **kwargs)


# ------------------------------------------------------------------------ formations
def delaunay_distance(n: int = 10, seed: int = 3) -> Formation:
    """n agents at random points, one distance per Delaunay edge (a triangulated graph)."""
    pts = np.random.default_rng(seed).uniform(0.0, 4.0, size=(n, 2))
    edges = set()
    for simplex in Delaunay(pts).simplices:
        for a in range(3):
            i, j = sorted((int(simplex[a]), int(simplex[(a + 1) % 3])))
            edges.add((i, j))
    return Formation.from_shape(pts, [Distance(i, j) for i, j in sorted(edges)])


def ring_displacement(n: int = 20, radius: float = 3.0) -> Formation:
    ang = 2 * np.pi * np.arange(n) / n
    pts = radius * np.column_stack([np.cos(ang), np.sin(ang)])
    return Formation.from_shape(pts, [Displacement(i, (i + 1) % n) for i in range(n)])


#: A slightly irregular octahedron: 6 agents, 12 edges (a triangulated convex polyhedron).
OCTAHEDRON = np.array(
    [
        [1.0, 0.05, 0.0],
        [-1.0, 0.0, 0.1],
        [0.0, 1.1, 0.0],
        [0.1, -1.0, 0.0],
        [0.0, 0.0, 0.9],
        [0.0, 0.1, -1.0],
    ]
)
OCTA_EDGES = [
    (i, j) for i in range(6) for j in range(i + 1, 6) if {i, j} not in ({0, 1}, {2, 3}, {4, 5})
]


def octahedron(kind) -> Formation:
    return Formation.from_shape(OCTAHEDRON, [kind(i, j) for i, j in OCTA_EDGES])


BEYOND = {
    "distance_delaunay10": ("distance", delaunay_distance, (1.0, 0.5)),
    "displacement_ring20": ("displacement", ring_displacement, (1.0, 0.5)),
    "displacement_3d": ("displacement", lambda: octahedron(Displacement), (1.0, 0.5, 0.2)),
    "distance_3d": ("distance", lambda: octahedron(Distance), (1.0, 0.5, 0.2)),
    "bearing_3d": ("bearing", lambda: octahedron(Bearing), (1.0, 0.5, 0.2)),
}


def _beyond_env(
    name: str, dt: float = 0.05, horizon: float = 40.0, offset: float = 0.1, seed: int = 0, **kwargs
):
    task, build, v = BEYOND[name]
    f = build()
    ref = f.reference_positions
    q0 = ref + offset * np.random.default_rng(seed).normal(size=ref.shape)
    env = _env(
        task,
        formation=f,
        initial_positions=q0,
        target_velocity=v,
        dt=dt,
        max_steps=int(round(horizon / dt)),
        **kwargs,
    )
    return env, f


# ------------------------------------------------------------------------ gains & API
def test_gains_defaults_are_the_paper_values_and_bad_gains_are_rejected():
    g = Gains()
    assert (g.D_t, g.D_f, g.D_d, g.D_b, g.d_a) == (1.0, 1.0, 1.0, 1.0, 3.0)
    assert [g.damping(k) for k in ("displacement", "distance", "bearing", "angle")] == [
        1.0,
        1.0,
        1.0,
        3.0,
    ]
    with pytest.raises(ValueError, match="D_d"):
        Gains(D_d=-1.0)
    with pytest.raises(ValueError, match="d_a"):
        Gains(d_a=float("nan"))
    with pytest.raises(ValueError, match="unknown constraint type"):
        g.damping("spring")


def test_controller_rejects_bad_input():
    env = _paper_env("distance")
    ctrl = PassivityController(env)
    obs, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match="unknown agents"):
        ctrl({"agent_9": obs["agent_0"]})
    with pytest.raises(ValueError, match="observations must be shaped"):
        ctrl.batch(np.zeros((2, 3, 5)))
    with pytest.raises(ValueError, match="gains"):
        PassivityController(env, gains={"D_t": 1.0})


@pytest.mark.parametrize("key", EXAMPLE_IDS)
def test_batch_matches_dict_call_on_stacked_states(key):
    env = _paper_env(key)
    ctrl = PassivityController(env)
    sim = env.unwrapped.engine.sim
    rng = np.random.default_rng(1)
    env.reset(seed=0)
    ref = env.unwrapped.formation.reference_positions
    stacked = []
    for _ in range(3):
        sim.set_state(ref + 0.3 * rng.normal(size=ref.shape), rng.normal(size=ref.shape), 0)
        stacked.append(sim.observations()[0])
    stacked = np.stack(stacked)  # (B, N, size)
    batch = ctrl.batch(stacked)
    for b in range(3):
        single = ctrl({a: stacked[b, k] for k, a in enumerate(env.possible_agents)})
        np.testing.assert_allclose(np.stack(list(single.values())), batch[b], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(ctrl.batch(stacked.reshape(1, 3, *stacked.shape[1:]))[0], batch)
    # the module functions are the same law (unclipped; the default clips to the action space)
    lay, g = ctrl.layout, ctrl.gains
    direct = velocity_force(lay, stacked, g, ctrl.friction, ctrl.target_velocity)
    law = direct + formation_force(lay, stacked, g)
    np.testing.assert_array_equal(law, PassivityController(env, clip=False).batch(stacked))
    np.testing.assert_array_equal(np.clip(law, *ctrl.action_bounds), batch)


def test_saturation_clips_to_the_action_space():
    env = _paper_env("distance", max_force=0.5)
    obs, _ = env.reset(seed=0)
    free = PassivityController(env, clip=False).batch(np.stack(list(obs.values())))
    assert np.abs(free).max() > 0.5  # the test is meaningful: the raw law exceeds the bound
    for ctrl in (PassivityController(env), PassivityController(env, saturate=True)):
        u = np.stack(list(ctrl(obs).values()))
        assert np.abs(u).max() <= 0.5
        np.testing.assert_allclose(u, np.clip(free, -0.5, 0.5), atol=1e-6)
    # the former opt-out name still gives the unbounded law
    old = PassivityController(env, saturate=False).batch(np.stack(list(obs.values())))
    np.testing.assert_array_equal(old, free)


# ------------------------------------------------------------------------ locality
def _neighbours(formation: Formation, i: int) -> set[int]:
    out = set()
    for c in formation.constraints:
        m = members(c)
        if i in m:
            out.update(m)
    return out - {i}


LOCALITY_CASES = [*EXAMPLE_IDS, "distance_delaunay10", "displacement_ring20", "bearing_3d"]


@pytest.mark.parametrize("case", LOCALITY_CASES)
def test_locality_only_the_neighbourhood_changes_an_agents_action(case):
    if case in BEYOND:
        env, f = _beyond_env(case)
    else:
        env = _paper_env(case)
        f = env.unwrapped.formation
    ctrl = PassivityController(env)
    env.reset(seed=0)
    sim = env.unwrapped.engine.sim
    rng = np.random.default_rng(7)
    n, d = f.n_agents, f.dim
    q_base = f.reference_positions + 0.2 * rng.normal(size=(n, d))
    v_base = rng.normal(size=(n, d))
    checked_outside = 0

    def action(i: int, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        sim.set_state(q, v, 0)
        obs = sim.observations()[0]
        return ctrl({a: obs[k] for k, a in enumerate(env.possible_agents)})[f"agent_{i}"]

    for i in range(n):
        u0 = action(i, q_base, v_base)
        nb = _neighbours(f, i)
        outside = [j for j in range(n) if j != i and j not in nb]
        if outside:
            q, v = q_base.copy(), v_base.copy()
            q[outside] += rng.normal(size=(len(outside), d))
            v[outside] += rng.normal(size=(len(outside), d))
            np.testing.assert_array_equal(action(i, q, v), u0)
            checked_outside += 1
        for j in nb:
            q = q_base.copy()
            q[j] += 0.05 * rng.normal(size=d)
            assert np.linalg.norm(action(i, q, v_base) - u0) > 1e-4, (i, j, "position")
            v = v_base.copy()
            v[j] += 0.5 * rng.normal(size=d)
            assert np.linalg.norm(action(i, q_base, v) - u0) > 1e-4, (i, j, "velocity")
        v = v_base.copy()
        v[i] += 0.5  # the agent's own state matters too
        assert np.linalg.norm(action(i, q_base, v) - u0) > 1e-4
    if case not in ("distance", "bearing"):
        assert checked_outside > 0  # every other case has agents outside some neighbourhood


# ------------------------------------------------------------------------ finite differences
def _fd_gradient(fun, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    grad = np.zeros_like(q)
    for idx in np.ndindex(q.shape):
        dq = np.zeros_like(q)
        dq[idx] = h
        grad[idx] = (fun(q + dq) - fun(q - dq)) / (2 * h)
    return grad


def fd_reference_force(formation: Formation, q, qdot, v, friction, gains: Gains) -> np.ndarray:
    """u^v − ∇E − Σ_g D_g c_g² ∇_q[e_g(q) · ė_g], all from finite differences of Formation.

    ė_g = d/dt e_g(q + t q̇) by central differences; c_g = ½ for distances (control Jacobian
    R^d = ½ ∂e/∂q, docs/theory.md §2), else 1, so Jᵀ D J q̇ = D c² ∇_q(e · ė) with ė held fixed.
    """

    def energy(x: np.ndarray) -> float:
        return float(formation.energy(x)[0])

    u = friction[:, None] * v - gains.D_t * (qdot - v) - _fd_gradient(energy, q)
    h = 1e-6
    for kind in formation.kinds:

        def err(x: np.ndarray, k: str = kind) -> np.ndarray:
            return formation.errors(x)[k][0]

        edot = (err(q + h * qdot) - err(q - h * qdot)) / (2 * h)
        c = 0.5 if kind == "distance" else 1.0

        def pairing(x: np.ndarray, k: str = kind, e: np.ndarray = edot) -> float:
            return float(np.sum(formation.errors(x)[k][0] * e))

        u = u - gains.damping(kind) * c**2 * _fd_gradient(pairing, q)
    return u


FD_CASES = [*EXAMPLE_IDS, "distance_3d", "bearing_3d", "displacement_3d"]


@pytest.mark.parametrize("case", FD_CASES)
def test_force_equals_minus_energy_gradient_minus_damping_by_finite_differences(case):
    gains = Gains(D_t=0.7, D_f=1.3, D_d=0.8, D_b=1.7, d_a=2.5)  # distinct: catches mix-ups
    if case in BEYOND:
        env, f = _beyond_env(case, friction=0.3)
    else:
        env = _paper_env(case, friction=0.3)
        f = env.unwrapped.formation
    ctrl = PassivityController(env, gains, clip=False)  # the law itself, unclipped
    env.reset(seed=0)
    sim = env.unwrapped.engine.sim
    rng = np.random.default_rng(11)
    for _ in range(3):
        q = f.reference_positions + 0.25 * rng.normal(size=f.reference_positions.shape)
        qdot = rng.normal(size=q.shape)
        sim.set_state(q, qdot, 0)
        u = ctrl.batch(sim.observations())[0]  # float64 observations: test the law itself
        ref = fd_reference_force(f, q, qdot, ctrl.target_velocity, ctrl.friction, gains)
        np.testing.assert_allclose(u, ref, rtol=1e-6, atol=1e-7)
        # the global-state reference used for the ODE is the same law
        glob = closed_loop_force(
            f, q[None], qdot[None], ctrl.target_velocity, ctrl.friction, gains
        )[0]
        np.testing.assert_allclose(u, glob, rtol=1e-10, atol=1e-10)


# ------------------------------------------------------------------------ ODE agreement
def _env_vs_ode(key: str, dt: float, window: float = 2.0, **kwargs) -> float:
    ex = next(e for e in EXAMPLES if e.key == key)
    return env_vs_ode(ex, dt, window, **kwargs).position_error


@pytest.mark.parametrize("key", EXAMPLE_IDS)
def test_env_closed_loop_matches_ode_to_first_order_in_dt(key):
    """Tolerance: max |q_env − q_ODE| over [0, 2 s] ≤ 3·dt m; halving dt halves it (±10 %)."""
    e1 = _env_vs_ode(key, 0.01)
    e2 = _env_vs_ode(key, 0.005)
    assert e1 <= 3 * 0.01
    assert 1.8 <= e1 / e2 <= 2.2, (e1, e2)


def test_ode_reference_detects_a_wrong_law():
    """The comparison can fail: the printed friction sign, with D^r ≠ 0, is far off."""
    assert _env_vs_ode("displacement_ring", 0.01, friction=0.5, printed_sign=True) > 0.3


# ------------------------------------------------------------------------ paper examples
def _run(env, ctrl=None):
    ctrl = PassivityController(env) if ctrl is None else ctrl
    (trace,) = rollout(env, ctrl, [0])
    return trace, episode_metrics(trace)


def _assert_converged(trace, m):
    assert not trace.terminated
    assert m.settling_time is not None, (m.final_formation_error, m.final_velocity_error)
    assert m.final_formation_error < 1e-2 and m.final_velocity_error < 1e-2
    assert m.hcl_monotone, m.hcl_max_increase


@pytest.mark.parametrize("key", EXAMPLE_IDS)
def test_paper_example_converges_with_monotone_hamiltonian_at_default_dt(key):
    """At the env default dt = 0.05 s: settles below 1e-2 within the horizon, H^cl never rises
    by more than H_RTOL·H^cl(0) in one step."""
    trace, m = _run(_paper_env(key))
    _assert_converged(trace, m)
    h = trace.series("hamiltonian")
    assert np.max(np.diff(h)) <= H_RTOL * h[0]
    assert h[-1] < 1e-3 * h[0]


@pytest.mark.slow
@pytest.mark.parametrize("key", EXAMPLE_IDS)
def test_paper_example_converges_with_monotone_hamiltonian_at_small_dt(key):
    trace, m = _run(_paper_env(key, dt=0.01))
    _assert_converged(trace, m)


def test_distance_example_folds_agents_1_and_3_from_the_paper_start():
    trace, m = _run(_paper_env("distance"))
    assert m.final_formation_error < 1e-6
    assert m.min_distance < 1e-3  # agents 1 and 3 (no shared constraint) meet


def test_printed_distance_targets_are_rejected_with_the_unmet_constraints():
    with pytest.raises(ValueError, match="cannot be realised.*Constraints not met"):
        Formation(4, 2, printed_distance_constraints())


# ------------------------------------------------------------------------ beyond the paper
@pytest.mark.parametrize("name", list(BEYOND))
def test_beyond_paper_formations_converge(name):
    horizon = 60.0 if name == "displacement_ring20" else 40.0
    env, f = _beyond_env(name, horizon=horizon)
    assert f.rigidity().is_rigid
    trace, m = _run(env)
    _assert_converged(trace, m)


def test_ring20_and_delaunay_formations_are_large():
    assert delaunay_distance().n_agents == 10 and len(delaunay_distance().constraints) >= 17
    assert ring_displacement().n_agents == 20


def test_plant_friction_corrected_sign_converges_printed_sign_leaves_steady_error():
    """With D^r = 0.5 the corrected +D^r v* converges; the printed −D^r v* settles at
    ξ = −2 D^r v* / (D^r + D^t) for every agent (the common mode sees no formation force)."""
    dr, dt_gain = 0.5, Gains().D_t
    trace, m = _run(_paper_env("displacement_ring", friction=dr))
    _assert_converged(trace, m)

    env = _paper_env("displacement_ring", friction=dr, max_steps=800)
    ctrl = PassivityController(env, printed_sign=True)
    (trace,) = rollout(env, ctrl, [0], record_states=True)
    v = env.unwrapped.config.target_velocity
    xi = np.asarray(trace.velocities[-1]) - v
    expected = -2 * dr * v / (dr + dt_gain)
    np.testing.assert_allclose(xi, np.broadcast_to(expected, xi.shape), atol=1e-3)
    assert trace.series("velocity_error")[-1] > 0.5


# ------------------------------------------------------------------------ valid actions
def _run_episode(env, ctrl, steps: int, seed: int = 0) -> int:
    """Steps an episode with ``ctrl``, checking every action against the action space."""
    obs, _ = env.reset(seed=seed)
    for t in range(steps):
        act = ctrl(obs)
        for a, u in act.items():
            assert env.action_space(a).contains(u), (a, u)
        obs, _, term, trunc, _ = env.step(act)
        if any(term.values()) or any(trunc.values()):
            return t + 1
    return steps


@pytest.mark.parametrize("conditions", ["saturated", "hard"])
def test_default_controller_acts_inside_the_action_space(task_name, conditions):
    """Issue 11: under the actuator limit the raw law exceeds the space; the default clips.
    Seed 2: a start from which every task's baseline runs all 60 steps without a collision
    under both conditions (under "hard", seed 0's bearing start collides at step 34)."""
    env = _env(task_name, conditions=conditions, max_steps=60)
    obs, _ = env.reset(seed=2)
    raw = PassivityController(env, clip=False).batch(np.stack(list(obs.values())))
    bound = env.unwrapped.config.max_force
    assert np.abs(raw).max() > bound  # meaningful: the unclipped law would be rejected
    assert _run_episode(env, PassivityController(env), 60, seed=2) == 60


def test_default_controller_on_large_forces():
    """A wide distance patch starts with forces far above 100 N: clipped by default, and the
    opt-out gives the law itself (which the env rejects)."""
    from formation_envs.shapes import triangulated

    env = _env("distance", formation=triangulated(9, "distance", spacing=10.0), max_steps=40)
    obs, _ = env.reset(seed=1)
    raw = PassivityController(env, clip=False).batch(np.stack(list(obs.values())))
    assert np.abs(raw).max() > env.unwrapped.config.max_force
    with pytest.raises(ValueError, match="exceeds the action space"):
        env.step(PassivityController(env, clip=False)(obs))
    assert _run_episode(env, PassivityController(env), 40) == 40


def test_clip_must_be_a_bool():
    with pytest.raises(ValueError, match="clip must be True or False"):
        PassivityController(_paper_env("distance"), clip="yes")


# ------------------------------------------------------------------------ from a config
def test_controller_from_config_equals_controller_from_env(task_preset):
    task, preset = task_preset
    env = _env(task, preset=preset, conditions="saturated")
    obs, _ = env.reset(seed=3)
    stacked = np.stack(list(obs.values()))
    from_env = PassivityController(env)
    from_cfg = PassivityController.from_config(env.unwrapped.config)
    assert from_cfg.agents == from_env.agents
    assert from_cfg.layout == from_env.layout
    np.testing.assert_array_equal(from_cfg.action_bounds[0], from_env.action_bounds[0])
    np.testing.assert_array_equal(from_cfg.action_bounds[1], from_env.action_bounds[1])
    np.testing.assert_array_equal(from_cfg.batch(stacked), from_env.batch(stacked))
    a, b = from_cfg(obs), from_env(obs)
    assert all(np.array_equal(a[k], b[k]) for k in obs)
    free = PassivityController.from_config(env.unwrapped.config, clip=False)
    np.testing.assert_array_equal(
        free.batch(stacked), PassivityController(env, clip=False).batch(stacked)
    )


def test_controller_from_config_rejects_other_objects():
    with pytest.raises(ValueError, match="EnvConfig"):
        PassivityController.from_config(_paper_env("distance"))


@pytest.mark.parametrize("task", ["distance", "bearing"])
def test_controller_speaks_the_normalised_action_space(task):
    """With ``normalize_actions=True`` the same law is emitted as u / max_force, in [−1, 1]."""
    mod = importlib.import_module(f"formation_envs.{task}_v0")
    plain = mod.parallel_env(preset="paper", max_force=10.0)
    unit = mod.parallel_env(preset="paper", max_force=10.0, normalize_actions=True)
    obs, _ = plain.reset(seed=0)
    unit.reset(seed=0)
    u = PassivityController(plain)(obs)
    a = PassivityController(unit)(obs)
    for agent in obs:
        np.testing.assert_allclose(a[agent] * 10.0, u[agent], rtol=1e-6)  # float32 actions
        assert unit.action_space(agent).contains(a[agent].astype(np.float32))
    # and stepping both envs gives the same next state
    plain.step(u)
    unit.step(a)
    np.testing.assert_allclose(unit.unwrapped.positions, plain.unwrapped.positions, atol=1e-6)


@pytest.mark.parametrize("task", sorted(TASKS))
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_formation_force_is_the_all_types_select_bit_for_bit(task, dtype):
    """formation_force (compiled, float64) is, bit for bit, the np.select over every registered
    type's numpy reference term, also for empty and failure-masked slots (all-zero one-hot:
    type 0) and non-finite entries (a masked inf slot gives 0·inf = NaN); float32 observations
    are computed in float64."""
    cfg = make_config(task, conditions="hard", max_steps=8)
    eng = Engine(cfg, 4)
    for c in range(4):
        eng.seed(c, c)
    eng.reset()
    for _ in range(6):  # the failure happens from 25 % of the horizon on
        eng.step(np.zeros((4, cfg.n_agents, cfg.dim)))
    lay, gains, rng = cfg.layout, Gains(), np.random.default_rng(0)
    good = eng.last_obs.astype(dtype)
    bad = good.copy().reshape(-1)
    hit = rng.integers(0, bad.size, bad.size // 10)
    bad[hit] = rng.choice(np.array([np.inf, -np.inf, np.nan, -0.0], dtype), hit.size)
    with np.errstate(all="ignore"):  # the inf/NaN entries are the point
        for obs in (good, bad.reshape(good.shape)):
            f = lay.unpack(obs.astype(np.float64))
            kind = np.argmax(f["kind"], axis=-1)[..., None]
            terms = [FORCE_TERMS[k](f, gains.damping(k)) for k in lay.kinds]
            want = np.sum(np.select([kind == c for c in range(lay.n_kinds)], terms) * f["mask"], -2)
            got = formation_force(lay, obs, gains)
            assert got.dtype == want.dtype and same_numbers(got, want)


def same_numbers(got: np.ndarray, want: np.ndarray) -> bool:
    """Bit for bit, except that a NaN may carry either sign (the numba kernel's NaN comes from
    the same operation, not always from the same operand)."""
    nan = np.isnan(want)
    return bool(np.array_equal(nan, np.isnan(got))) and got[~nan].tobytes() == want[~nan].tobytes()

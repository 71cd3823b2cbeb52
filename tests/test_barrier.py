"""The collision barrier energy: derivatives, forces as gradients, dissipation, the r_min bound."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from baselines.barrier import Barrier
from formation_envs import Distance, Formation

B = Barrier(radius=0.05, range=0.5, gain=0.1, damping=1.0)


def test_derivatives_match_finite_differences():
    r = np.linspace(0.06, 0.49, 200)
    h = 1e-6
    fd1 = (B.potential(r + h) - B.potential(r - h)) / (2 * h)
    fd2 = (B.derivative(r + h) - B.derivative(r - h)) / (2 * h)
    np.testing.assert_allclose(B.derivative(r), fd1, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(B.stiffness(r), fd2, rtol=1e-6, atol=1e-6)


def test_zero_and_c1_at_the_range_unbounded_at_the_radius():
    assert B.potential(0.5) == 0 and B.derivative(0.5) == 0 and B.potential(0.7) == 0
    assert B.potential(0.5 - 1e-9) < 1e-12 and abs(B.derivative(0.5 - 1e-9)) < 1e-6
    assert B.potential(0.05) == np.inf and B.potential(0.01) == np.inf
    assert B.potential(0.05 + 1e-6) > 1e9


def test_forces_are_minus_the_gradient_of_the_pair_energy():
    rng = np.random.default_rng(0)
    barrier = Barrier(radius=0.05, range=0.8, gain=0.1, damping=0.0)
    for d in (2, 3):
        q = rng.uniform(0, 1.0, size=(5, d))
        q[1] = q[0] + 0.2 * np.eye(d)[0]  # one pair well inside the range
        f = barrier.forces(q, np.zeros_like(q))
        grad = np.zeros_like(q)
        h = 1e-7
        for idx in np.ndindex(q.shape):
            up, down = q.copy(), q.copy()
            up[idx] += h
            down[idx] -= h
            grad[idx] = (barrier.energy(up) - barrier.energy(down)) / (2 * h)
        np.testing.assert_allclose(f, -grad, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(f.sum(axis=0), 0.0, atol=1e-9)  # action = reaction


def test_damping_along_the_line_of_approach_only_dissipates():
    rng = np.random.default_rng(1)
    damped, undamped = B, Barrier(radius=0.05, range=0.5, gain=0.1, damping=0.0)
    for _ in range(200):
        q = rng.uniform(0, 0.6, size=(4, 2))
        v = rng.normal(size=(4, 2))
        extra = damped.forces(q, v) - undamped.forces(q, v)
        assert np.sum(extra * v) <= 1e-12


@pytest.mark.parametrize("speed", [0.5, 2.0, 8.0])
@pytest.mark.parametrize("damping", [0.0, 1.0])
def test_head_on_approach_never_breaks_the_energy_bound(speed, damping):
    """Two unit masses thrown at each other: V = ½Σ|q̇|² + Φ is conserved (b = 0) or falls, and
    the closest approach stays above r_min(V(0)) > r_c (solve_ivp, rtol 1e-10)."""
    barrier = Barrier(radius=0.05, range=0.5, gain=0.1, damping=damping)
    q0 = np.array([[0.0, 0.0], [0.45, 0.001]])
    v0 = np.array([[speed, 0.0], [-speed, 0.0]])

    def rhs(_t, x):
        q, v = x[:4].reshape(2, 2), x[4:].reshape(2, 2)
        return np.concatenate([v.ravel(), barrier.forces(q, v).ravel()])

    def energy(x):
        q, v = x[:4].reshape(2, 2), x[4:].reshape(2, 2)
        return 0.5 * np.sum(v * v) + barrier.energy(q)

    x0 = np.concatenate([q0.ravel(), v0.ravel()])
    sol = solve_ivp(rhs, (0, 1.0), x0, method="DOP853", rtol=1e-10, atol=1e-12, max_step=1e-3)
    e = np.array([energy(x) for x in sol.y.T])
    gap = np.linalg.norm(sol.y[0:2] - sol.y[2:4], axis=0)
    bound = barrier.min_distance(e[0])
    assert np.all(np.diff(e) <= 1e-8 * e[0])
    assert gap.min() >= bound - 1e-9
    assert bound > barrier.radius
    if damping == 0:  # the bound is attained up to the sideways offset: it is tight
        assert gap.min() < bound + 0.02


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"radius": 0.0}, "radius"),
        ({"range": 0.04}, "range R"),
        ({"gain": -1.0}, "gain"),
        ({"damping": -1.0}, "damping"),
        ({"gain": float("nan")}, "gain"),
        ({"range": True}, "range"),
    ],
)
def test_bad_parameters_are_named(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        Barrier(**kwargs)
    with pytest.raises(ValueError, match="energy"):
        B.min_distance(-1.0)


def _closed_loop_with_barrier(formation, q0, qdot0, v, barrier, horizon, gains=None):
    """The paper's law (global state, baselines.reference) plus every pair's barrier force,
    unit masses, no friction, integrated by solve_ivp: positions, velocities and
    V = H^cl + ΣΦ at the samples."""
    from baselines.passivity import Gains
    from baselines.reference import closed_loop_force

    gains = Gains() if gains is None else gains
    n, d = q0.shape
    zero = np.zeros(n)

    def rhs(_t, x):
        q, qdot = x[: n * d].reshape(1, n, d), x[n * d :].reshape(1, n, d)
        u = closed_loop_force(formation, q, qdot, v, zero, gains) + barrier.forces(q, qdot)
        return np.concatenate([qdot.ravel(), u.ravel()])

    times = np.linspace(0.0, horizon, 801)
    x0 = np.concatenate([q0.ravel(), qdot0.ravel()])
    sol = solve_ivp(rhs, (0.0, horizon), x0, method="DOP853", t_eval=times, rtol=1e-10, atol=1e-10)
    assert sol.success, sol.message
    q = sol.y[: n * d].T.reshape(-1, n, d)
    qdot = sol.y[n * d :].T.reshape(-1, n, d)
    xi = qdot - v
    value = 0.5 * np.sum(xi * xi, axis=(1, 2)) + formation.energy(q) + barrier.energy(q)
    return q, qdot, value


def _closest(q):
    i, j = np.triu_indices(q.shape[1], k=1)
    return np.linalg.norm(q[:, i] - q[:, j], axis=-1).min(axis=1)


def test_the_barrier_keeps_the_folding_distance_example_apart():
    """From the paper's start, example 2 folds two agents onto one point (docs/paper_results.md);
    with the barrier the energy V = H^cl + ΣΦ never rises and no pair comes closer than
    r_min(V(0)), the continuous-time guarantee of docs/theory.md §11."""
    from formation_envs.tasks import TASKS

    ex = TASKS["distance"].presets["paper"]
    v = np.asarray(ex.target_velocity, dtype=float)
    q0 = np.asarray(ex.initial_positions, dtype=float)
    q, _, value = _closed_loop_with_barrier(ex.formation, q0, np.zeros_like(q0), v, B, 20.0)
    assert np.all(np.diff(value) <= 1e-9 * value[0])
    closest = _closest(q)
    assert closest.min() >= B.min_distance(value[0]) - 1e-9
    assert closest[-1] > 0.2  # not folded: the two agents stay well apart


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("seed", range(4))
def test_adversarial_starts_never_break_the_bound(dim, seed):
    """Random rigid distance formations, two agents thrown straight at each other at up to
    5 m/s on top of random velocities: V never rises and every pair stays beyond r_min(V(0))."""
    rng = np.random.default_rng(seed)
    n = 5
    shape = rng.uniform(0.0, 2.0, size=(n, dim))
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    formation = Formation.from_shape(shape, [Distance(i, j) for i, j in pairs])
    q0 = shape + rng.normal(scale=0.3, size=shape.shape)
    qdot0 = rng.normal(scale=0.5, size=shape.shape)
    a, b = rng.choice(n, size=2, replace=False)
    gap = q0[b] - q0[a]
    qdot0[a] += 5.0 * gap / np.linalg.norm(gap)
    qdot0[b] -= 5.0 * gap / np.linalg.norm(gap)
    v = rng.normal(size=dim)
    q, _, value = _closed_loop_with_barrier(formation, q0, qdot0, v, B, 4.0)
    assert np.all(np.diff(value) <= 1e-9 * value[0])
    assert _closest(q).min() >= B.min_distance(value[0]) - 1e-9


# ------------------------------------------------------------------ the barrier controller
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra.numpy import arrays  # noqa: E402

from baselines.barrier import serve_first  # noqa: E402
from baselines.passivity import PassivityController  # noqa: E402
from baselines.rollout import rollout  # noqa: E402
from formation_envs.config import make_config  # noqa: E402
from formation_envs.tasks import TASKS  # noqa: E402

#: components 0 or of magnitude 1e-6 … 50 N (the test recovers s from the sum, which round-off
#: at subnormal magnitudes would swamp)
forces = arrays(
    float, (6, 2),
    elements=st.one_of(st.just(0.0), st.floats(1e-6, 50), st.floats(-50, -1e-6)),
)  # fmt: skip


@settings(max_examples=300, deadline=None)
@given(p=forces, x=forces, limit=st.sampled_from([None, 0.5, 2.0, 30.0]),
       kind=st.sampled_from(["norm", "box"]))  # fmt: skip
def test_serve_first_keeps_the_budget_and_serves_the_priority_first(p, x, limit, kind):
    bound = 10.0
    u = serve_first(p, x, bound, limit, kind)
    eps = 1e-9
    assert np.all(np.abs(u) <= bound + eps)
    if limit is not None:
        size = np.linalg.norm(u, axis=-1) if kind == "norm" else np.abs(u).max(axis=-1)
        assert np.all(size <= limit + eps)
    # the priority part: p itself where p fits, else p scaled down (same direction); the rest
    # is s·x with s ∈ [0, 1]; a sum inside the budget is returned unchanged
    box = bound if limit is None or kind == "norm" else min(bound, limit)
    fits = np.abs(p).max(axis=-1) <= box
    if limit is not None and kind == "norm":
        fits &= np.linalg.norm(p, axis=-1) <= limit
    total = p + x
    inside = np.abs(total).max(axis=-1) <= box
    if limit is not None and kind == "norm":
        inside &= np.linalg.norm(total, axis=-1) <= limit
    np.testing.assert_allclose(u[inside & fits], total[inside & fits], atol=1e-12)
    rest = u[fits] - p[fits]
    xs = x[fits]
    s = np.einsum("ki,ki->k", rest, xs) / np.maximum(np.einsum("ki,ki->k", xs, xs), 1e-300)
    np.testing.assert_allclose(rest, s[:, None] * xs, atol=1e-9)
    # s is recovered from (p + s x) − p: its round-off grows as |p| / |x|
    tol = 1e-12 * (1 + np.abs(p[fits]).max(-1) / np.maximum(np.abs(xs).max(-1), 1e-300))
    assert np.all((s >= -tol) & (s <= 1 + tol))


def test_the_barrier_needs_neighbour_slots_and_enough_sensing_range():
    with pytest.raises(ValueError, match="neighbours=k"):
        PassivityController.from_config(make_config("distance"), barrier=True)
    with pytest.raises(ValueError, match="below the barrier range"):
        PassivityController.from_config(
            make_config("distance", neighbours=3, sensing_radius=0.3), barrier=True
        )
    with pytest.raises(ValueError, match="barrier must be"):
        PassivityController.from_config(make_config("distance", neighbours=3), barrier="yes")


@pytest.mark.parametrize("task", sorted(TASKS))
def test_the_observed_barrier_force_is_the_all_pairs_force(task):
    """From its own neighbour slots each agent computes exactly its share of Barrier.forces,
    the centralised all-pairs force (every agent sensed: k = N − 1, ρ ≥ R)."""
    cfg = make_config(task, neighbours="all", collisions="any", start_noise=0.6)
    from formation_envs.engine import Engine

    eng = Engine(cfg, 16)
    for b in range(16):
        eng.seed(b, b)
    obs = eng.reset().astype(float)
    rng = np.random.default_rng(0)
    eng.sim.set_state(eng.sim.q * 0.3, rng.normal(size=eng.sim.qdot.shape))  # pairs in range
    obs = eng.observations().astype(float)
    local = B.observed_force(cfg.layout, obs)
    central = B.forces(eng.sim.q, eng.sim.qdot)
    assert np.abs(central).max() > 0.1  # some pairs are inside the range
    np.testing.assert_allclose(local, central, rtol=1e-5, atol=1e-5)  # float32 observations


def _episodes(task, seeds, conditions=None, **kw):
    cfg = make_config(task, conditions=conditions, collisions="any", neighbours="all", **kw)
    ctrl = PassivityController.from_config(cfg, barrier=True)
    return cfg, rollout(cfg, ctrl, seeds, record_states=True)


def _check_bound(traces, barrier):
    """No collision of any pair, and every pair beyond r_min(V(0)), V = H^cl + ΣΦ."""
    for tr in traces:
        assert not tr.terminated, f"seed {tr.seed} collided"
        q = np.asarray(tr.positions)
        v0 = tr.series("hamiltonian")[0] + float(barrier.energy(q[0]))
        assert tr.series("min_distance").min() >= barrier.min_distance(v0), f"seed {tr.seed}"


@pytest.mark.parametrize("task", sorted(TASKS))
def test_the_barrier_baseline_keeps_every_pair_apart_from_random_starts(task):
    _, traces = _episodes(task, range(64))
    _check_bound(traces, B)


@pytest.mark.parametrize(("task", "dim"), [("displacement", 3), ("distance", 3), ("bearing", 3),
                                           ("distance", 2), ("angle", 2)])  # fmt: skip
def test_the_barrier_baseline_keeps_lattice_formations_apart(task, dim):
    _, traces = _episodes(task, range(16), n_agents=7, dim=dim)
    _check_bound(traces, B)


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(TASKS))
def test_the_barrier_baseline_keeps_every_pair_apart_from_1000_starts(task):
    _, traces = _episodes(task, range(2_000_000, 2_001_000))
    _check_bound(traces, B)


def test_without_the_barrier_the_same_starts_collide():
    """The check above can fail: the paper's law alone collides on some of these starts."""
    hits = 0
    for task in ("distance", "angle", "heterogeneous"):
        cfg = make_config(task, collisions="any")
        traces = rollout(cfg, PassivityController.from_config(cfg), range(64))
        hits += sum(t.terminated for t in traces)
    assert hits > 0


@pytest.mark.parametrize("closing", [False, True])
def test_the_sampled_barrier_limit_matches_the_held_loops_eigenvalues(closing):
    """The pair's relative coordinate x under the held barrier spring and damping: x_{k+1} from
    the exact hold of ẍ = −K x_k − C ẋ_k; stable (spectral radius < 1) iff dt < max_stable_dt."""
    rng = np.random.default_rng(2)
    for _ in range(200):
        r, m, dt_ = rng.uniform(0.06, 0.49), rng.uniform(0.5, 2.0), rng.uniform(0.005, 0.2)
        dmp = rng.uniform(0.0, 3.0)
        k = 2 * float(B.stiffness(r)) / m
        c = (2 * B.damping * closing + dmp) / m
        a = np.array([[1 - k * dt_**2 / 2, dt_ - c * dt_**2 / 2], [-k * dt_, 1 - c * dt_]])
        rho = np.abs(np.linalg.eigvals(a)).max()
        limit = B.max_stable_dt(r, m, dmp, closing)
        if abs(dt_ - limit) > 1e-6 * limit:
            assert (rho < 1) == (dt_ < limit), (r, m, dt_, dmp, rho, limit)
    r_s = B.sampled_radius(0.05, 1.0, 1.0, closing)
    assert (
        B.max_stable_dt(r_s * 1.001, closing=closing)
        >= 0.05
        > B.max_stable_dt(r_s * 0.999, closing=closing)
    )

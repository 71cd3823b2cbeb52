"""Sampled-data stability bound of the passivity baseline (baselines.stability)."""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
from scipy.optimize import brentq

from baselines.paper import EXAMPLES, make_example_env
from baselines.passivity import Gains, PassivityController
from baselines.rollout import rollout
from baselines.stability import (
    CHECK_MAX_DOF,
    DENSE_MAX,
    DT_RTOL,
    SampledDataStabilityWarning,
    _Loop,
    linearise,
    max_stable_dt,
    perturbation_groups,
    spectral_radius,
)
from formation_envs import displacement_v0, distance_v0
from formation_envs.config import make_config
from formation_envs.constraints import Displacement, Distance
from formation_envs.formation import Formation
from formation_envs.shapes import ring, triangulated


def henneberg(n: int = 10, seed: int = 0) -> tuple[Formation, np.ndarray]:
    """Agents uniform in [−3, 3]², each new one joined to two earlier ones by distances, and a
    start with every agent 0.15 m off the shape."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-3, 3, size=(n, 2))
    cs = [Distance(0, 1)]
    for k in range(2, n):
        a, b = rng.choice(k, size=2, replace=False)
        cs += [Distance(int(a), k), Distance(int(b), k)]
    off = rng.normal(size=(n, 2))
    off *= 0.15 / np.linalg.norm(off, axis=1, keepdims=True)
    return Formation.from_shape(pos, cs), pos + off


def _run(formation, start, dt, seconds):
    env = distance_v0.parallel_env(
        formation=formation,
        initial_positions=start,
        dt=dt,
        max_steps=int(round(seconds / dt)),
        max_force=1e12,
    )
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", SampledDataStabilityWarning)
        ctrl = PassivityController(env, saturate=True)
        (trace,) = rollout(env, ctrl, [0])
    env.close()
    return trace.series("hamiltonian"), trace.series("formation_error")


# ------------------------------------------------------------------------------ closed form
def _jury_bound(m: float, c: float, d_f: float, d_t: float) -> float:
    """First unstable period of a 2-agent displacement formation, derived by hand.

    Relative coordinate z = q_1 − q_0 (per axis): m z̈ = −c ż + f, f = −k z̄ − b ż held over h,
    k = 2, b = 2 D^f + D^t. With a = c/m, δ = e^{−ah}, φ₁ = (1 − δ)/a, φ₂ = (h − φ₁)/a:

        Φ = [[1 − kφ₂/m, φ₁ − bφ₂/m], [−kφ₁/m, δ − bφ₁/m]],
        T = tr Φ = 1 + δ − (kφ₂ + bφ₁)/m,   D = det Φ = δ − bφ₁/m + k(φ₁² − δφ₂)/m.

    Jury: |λ| < 1 iff 1 − T + D > 0 (= k(φ₂(1 − δ) + φ₁²)/m, always), 1 + T + D > 0 and
    |D| < 1. The common mode's velocity obeys v⁺ = (δ − D^t φ₁/m) v: stable iff
    1 + δ − D^t φ₁/m > 0. The bound is the first h at which any of these fails.
    """
    k, b = 2.0, 2.0 * d_f + d_t

    def coeffs(h):
        if c == 0:
            return 1.0, h, h * h / 2
        a = c / m
        delta = np.exp(-a * h)
        phi1 = (1 - delta) / a
        return delta, phi1, (h - phi1) / a

    def conditions(h):
        delta, p1, p2 = coeffs(h)
        t = 1 + delta - (k * p2 + b * p1) / m
        det = delta - b * p1 / m + k * (p1 * p1 - delta * p2) / m
        return np.array([1 + t + det, 1 - det, 1 + det, 1 + delta - d_t * p1 / m])

    grid = np.geomspace(1e-4, 1e3, 20000)
    values = np.array([conditions(h) for h in grid])
    bad = np.argmax(np.any(values <= 0, axis=1))
    assert bad > 0
    which = int(np.argmax(values[bad] <= 0))
    return brentq(lambda h: conditions(h)[which], grid[bad - 1], grid[bad], xtol=1e-14)


@pytest.mark.parametrize(
    ("m", "c", "d_f", "d_t"),
    [(1.0, 0.0, 1.0, 1.0), (4.0, 0.0, 1.0, 1.0), (1.0, 0.0, 0.0, 0.1), (2.0, 0.7, 1.0, 0.5),
     (1.0, 3.0, 0.2, 0.1), (0.5, 10.0, 1.0, 1.0)],
)  # fmt: skip
def test_two_agent_bound_matches_the_closed_form(m, c, d_f, d_t):
    f = Formation(2, 2, [Displacement(0, 1, (1.0, 0.5))])
    got = max_stable_dt(f, Gains(D_t=d_t, D_f=d_f), masses=m, friction=c)
    want = _jury_bound(m, c, d_f, d_t)
    assert got == pytest.approx(want, rel=3 * DT_RTOL)
    assert got <= want * (1 + 1e-12)  # the returned period itself is stable
    if c == 0:  # frictionless: min(2m/b, 2b/k) with k = 2, b = 2 D^f + D^t
        b = 2 * d_f + d_t
        assert want == pytest.approx(min(2 * m / b, b), rel=1e-9)


def test_linearisation_matches_the_rigidity_matrix():
    """Distance: K = −2 RᵀR = −½ JᵀJ and C = −D^t I − D^d RᵀR with J = ∂e/∂q = 2R."""
    f, _ = henneberg(6, seed=3)
    gains = Gains(D_t=0.7, D_d=1.3)
    stiffness, damping = linearise(f, gains, np.ones(6), np.zeros(6), np.array([0.4, -1.0]))
    jac = f.jacobian(f.reference_positions)[0]
    gram = jac.T @ jac
    scale = np.max(np.abs(gram))
    np.testing.assert_allclose(stiffness, -0.5 * gram, atol=1e-8 * scale)
    np.testing.assert_allclose(damping, -0.7 * np.eye(12) - 1.3 / 4 * gram, atol=1e-8 * scale)


# ------------------------------------------------------------------------------ the env
def test_ten_agent_distance_formation_warns_at_the_default_dt():
    f, start = henneberg()
    env = distance_v0.parallel_env(formation=f, initial_positions=start)
    bound = max_stable_dt(env.unwrapped.config)
    assert bound < env.unwrapped.config.dt == 0.05
    with pytest.warns(SampledDataStabilityWarning, match=f"max_stable_dt = {bound:.4g} s"):
        ctrl = PassivityController(env)
    assert ctrl.max_stable_dt() == bound
    fine = distance_v0.parallel_env(formation=f, initial_positions=start, dt=0.5 * bound)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SampledDataStabilityWarning)
        PassivityController(fine)


def test_half_the_bound_converges_and_a_few_times_it_diverges():
    f, start = henneberg()
    bound = max_stable_dt(f)
    h, err = _run(f, start, 0.5 * bound, 15.0)
    assert err[-1] < 1e-3 * err[0]
    assert np.all(np.diff(h) <= 1e-9 * h[0])  # H^cl non-increasing
    h, err = _run(f, start, 3.0 * bound, 5.0)
    assert not np.all(np.isfinite(h)) or np.nanmax(h) > 1e3 * h[0]


def test_two_agent_env_converges_below_and_diverges_above_the_bound():
    f = Formation(2, 2, [Displacement(0, 1, (1.0, 0.0))])
    bound = max_stable_dt(f)  # 2/3 s for the paper's gains (closed form above)
    start = np.array([[0.0, 0.0], [1.3, 0.2]])
    for dt, converges in ((0.9 * bound, True), (1.2 * bound, False)):
        env = displacement_v0.parallel_env(
            formation=f, initial_positions=start, dt=dt, max_steps=200, max_force=1e12
        )
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", SampledDataStabilityWarning)
            (trace,) = rollout(env, PassivityController(env, saturate=True), [0])
        err = trace.series("formation_error")
        assert (err[-1] < 1e-3 * err[0]) == converges, dt


@pytest.mark.parametrize("example", EXAMPLES, ids=lambda e: e.key)
def test_paper_presets_do_not_warn_at_the_default_dt(example):
    env = make_example_env(example, 0.05)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SampledDataStabilityWarning)
        ctrl = PassivityController(env)
    assert ctrl.max_stable_dt() > 0.05


# ------------------------------------------------------------------------------ directions
def test_masses_gains_friction_and_size_move_the_bound_the_expected_way():
    f, _ = henneberg()
    base = max_stable_dt(f)
    assert max_stable_dt(f, masses=2.0) > base  # heavier agents: slower modes
    assert max_stable_dt(f, Gains(D_d=2.0)) < base  # stiffer damping feedback: faster modes
    assert max_stable_dt(f, Gains(D_d=0.5)) > base
    bigger = Formation.from_shape(
        2.0 * f.reference_positions, [Distance(c.tail, c.head) for c in f.constraints]
    )
    ratio = max_stable_dt(bigger) / base
    assert ratio == pytest.approx(0.25, rel=0.05)  # distance stiffness grows with |z|²
    # lightly damped 2-agent loop: plant friction (exact in the ZOH) raises the bound
    two = Formation(2, 2, [Displacement(0, 1, (1.0, 0.0))])
    light = Gains(D_t=0.1, D_f=0.0)
    bounds = [max_stable_dt(two, light, friction=c) for c in (0.0, 0.5, 2.0, 10.0)]
    assert np.all(np.diff(bounds) > 0)


def test_neutral_directions_only():
    """Rotations/translations of the shape are neutral; undamped drift is excluded only when
    nothing damps it (D^t = D^r = 0); with no damping at all no period is stable."""
    f, _ = henneberg()
    assert 0 < max_stable_dt(f, Gains(D_t=0.0)) < np.inf
    assert max_stable_dt(f, Gains(D_t=0.0, D_d=0.0)) == 0.0
    assert max_stable_dt(f, Gains(D_t=0.0), friction=0.5) > 0
    flexible = ring(6, "distance")  # the flexes have zero stiffness: neutral as well
    assert not flexible.rigidity().is_rigid
    assert 0 < max_stable_dt(flexible) < np.inf


def test_bad_inputs_name_the_argument():
    f, _ = henneberg(4)
    with pytest.raises(ValueError, match="masses"):
        max_stable_dt(f, masses=-1.0)
    with pytest.raises(ValueError, match="friction"):
        max_stable_dt(f, friction=[0.1, 0.2])
    with pytest.raises(ValueError, match="target_velocity"):
        max_stable_dt(f, target_velocity=[1.0])
    with pytest.raises(TypeError, match="gains"):
        max_stable_dt(f, gains={"D_t": 1.0})
    with pytest.raises(TypeError, match="config_or_formation"):
        max_stable_dt("distance")


def test_scale_free_formations_are_linearised_at_the_start_size():
    """Bearing/angle stiffness falls as 1/size², so their bound depends on the size the env
    runs at: the config's initial positions, else the unit-size reference."""
    cfg = make_config("angle", preset="paper")
    f = cfg.formation
    i, j = f.sensing_pairs.T
    size = float(
        np.mean(np.linalg.norm(cfg.initial_positions[j] - cfg.initial_positions[i], axis=1))
    )
    assert size > 1.5  # the paper's q(0) is about twice the unit-size reference
    assert max_stable_dt(cfg) == pytest.approx(max_stable_dt(f, size=size), rel=2 * DT_RTOL)
    assert max_stable_dt(f, size=size) > 2 * max_stable_dt(f)
    assert max_stable_dt(f, size=1.0) == pytest.approx(max_stable_dt(f), rel=2 * DT_RTOL)
    distance = make_config("distance", preset="paper")  # sized by its targets: no effect
    assert max_stable_dt(distance.formation, size=7.0) == max_stable_dt(distance.formation)
    with pytest.raises(ValueError, match="size"):
        max_stable_dt(f, size=-1.0)


@pytest.mark.parametrize("dim", [2, 3])
def test_complete_displacement_graph_matches_its_modal_closed_form(dim):
    """K_N displacement: every non-trivial mode has Laplacian eigenvalue N, so each is the
    2-agent loop above with k = N, b = D^t + D^f N: frictionless bound min(2m/b, 2b/k)."""
    n = 5
    pos = np.random.default_rng(dim).normal(size=(n, dim))
    f = Formation.from_shape(
        pos, [Displacement(i, j) for i, j in itertools.combinations(range(n), 2)]
    )
    for gains, m in ((Gains(), 1.0), (Gains(D_t=0.2, D_f=0.05), 2.0)):
        b, k = gains.D_t + gains.D_f * n, float(n)
        want = min(2 * m / b, 2 * b / k)
        assert max_stable_dt(f, gains, masses=m) == pytest.approx(want, rel=3 * DT_RTOL)


# ------------------------------------------------------------------------------ large formations
def _one_at_a_time(f, gains, m, fr, v):
    """K and C by perturbing one coordinate per copy (4dN copies): what linearise's grouped
    perturbations must reproduce."""
    from baselines.reference import closed_loop_force

    dof = f.n_agents * f.dim
    ref = f.reference_positions
    h = 1e-5 * float(np.mean(np.linalg.norm(np.diff(ref[f.sensing_pairs], axis=1), axis=-1)))
    eye = np.eye(dof).reshape(dof, f.n_agents, f.dim) * h
    zero = np.zeros_like(eye)
    q = ref + np.concatenate([eye, -eye, zero, zero])
    qdot = v + np.concatenate([zero, zero, eye, -eye])
    u = closed_loop_force(f, q, qdot, v, fr, gains).reshape(4, dof, dof)
    return (u[0] - u[1]).T / (2 * h), (u[2] - u[3]).T / (2 * h)


@pytest.mark.parametrize(
    "formation",
    [
        lambda: triangulated(60, "distance"),
        lambda: ring(9, "bearing"),
        lambda: make_config("angle", preset="paper").formation,
        lambda: make_config("heterogeneous", preset="paper").formation,
    ],
    ids=["lattice", "bearing-ring", "angle", "heterogeneous"],
)
def test_grouped_perturbations_give_the_one_at_a_time_linearisation(formation):
    f = formation()
    n = f.n_agents
    args = (f, Gains(D_t=0.7), np.linspace(1, 2, n), np.linspace(0, 0.5, n), np.full(f.dim, 0.3))
    colour, near = perturbation_groups(f)
    assert colour.max() + 1 < n or n <= 4  # fewer copies than agents on any sparse graph
    for got, want in zip(linearise(*args), _one_at_a_time(*args), strict=True):
        np.testing.assert_array_equal(got, want)  # bit for bit


def test_sparse_spectral_radius_equals_the_dense_one():
    """Just above DENSE_MAX non-neutral directions: ARPACK's radius (converged, not the dense
    fallback) is the dense one, at a stable and at an unstable period."""
    f = triangulated(110, "distance", spacing=2.0)
    assert 2 * f.n_agents * f.dim - 3 > DENSE_MAX
    loop = _Loop(f, Gains(), np.ones(110), np.full(110, 0.2), np.zeros(2))
    assert loop.sparse
    for dt, stable in ((0.02, True), (0.2, False)):
        sparse = loop._sparse_radius(dt)
        assert sparse is not None and (sparse < 1.0) == stable
        assert sparse == pytest.approx(loop._dense_radius(dt), rel=1e-7), dt


def _distance_modal_bound(f, gains: Gains) -> float:
    """Frictionless, unit masses, one distance law: K = −½ JᵀJ and C = −D^t I − (D^d/4) JᵀJ
    decouple into 1-D loops (docs/theory.md §7), stiffness κ (eigenvalues of ½ JᵀJ) and damping
    b = D^t + (D^d/2) κ, each stable iff dt < min(2b/κ, 2m/b)."""
    jac = f.jacobian(f.reference_positions)[0]
    kappa = np.linalg.eigvalsh(0.5 * jac.T @ jac)
    kappa = kappa[kappa > 1e-9 * kappa.max()]  # the trivial motions are neutral
    b = gains.D_t + 0.5 * gains.damping("distance") * kappa
    return float(min(np.min(2 * b / kappa), np.min(2 / b), 2 / gains.D_t))


def test_a_320_agent_distance_formation_warns_above_its_modal_bound():
    """dN = 640 > CHECK_MAX_DOF: the controller checks ρ(Φ(dt)) on the sparse map (issue 27,
    item 7); the bound comes from the modal closed form, independently of the code."""
    f = triangulated(320, "distance", spacing=3.0)
    assert f.n_agents * f.dim > CHECK_MAX_DOF
    bound = _distance_modal_bound(f, Gains())
    assert bound < 0.05  # the default period is unstable here
    env = distance_v0.parallel_env(formation=f)
    with pytest.warns(SampledDataStabilityWarning, match="dt = 0.05 s is unstable"):
        PassivityController(env)
    inside = distance_v0.parallel_env(formation=f, dt=0.98 * bound)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SampledDataStabilityWarning)
        PassivityController(inside)
    assert spectral_radius(f, 0.98 * bound) < 1.0 <= spectral_radius(f, 1.02 * bound)


@pytest.mark.slow
def test_the_warning_of_a_large_formation_means_divergence():
    """The warned 320-agent formation near its target: the baseline leaves it at dt = 0.05 s
    (collision or blow-up, the episode ends) and settles at a period inside the bound."""
    f = triangulated(320, "distance", spacing=3.0)
    start = f.reference_positions + 0.02 * np.random.default_rng(0).normal(size=(320, 2))
    ends = {}
    for dt in (0.05, 0.5 * _distance_modal_bound(f, Gains())):
        env = distance_v0.parallel_env(
            formation=f, initial_positions=start, dt=dt, max_steps=150, max_force=1e12
        )
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", SampledDataStabilityWarning)
            (trace,) = rollout(env, PassivityController(env, saturate=True), [0])
        ends[dt] = trace.series("formation_error")
    unstable, stable = ends.values()
    assert len(unstable) < 151 or not np.isfinite(unstable[-1]) or unstable[-1] > 1e3 * unstable[0]
    assert len(stable) == 151 and stable[-1] < stable[0]


@pytest.mark.parametrize("dt", [0.0, -0.1, np.nan, np.inf, True, "0.05", None])
def test_spectral_radius_rejects_a_bad_period(dt):
    with pytest.raises(ValueError, match="dt must be a finite number > 0"):
        spectral_radius(ring(5), dt)

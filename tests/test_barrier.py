"""The collision barrier energy: derivatives, forces as gradients, dissipation, the r_min bound."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from baselines.barrier import Barrier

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

"""Signed-area constraints (docs/theory.md §6) against independent references.

* the area against the shoelace formula, its Jacobian against the rows written out from the
  convention and against central finite differences, the energy gradient against finite
  differences of the energy (= Jᵀe);
* invariances: translations and rotations keep A, scaling and reflections change it;
* the local controller against the global closed loop −Jᵀ(e + D^s J q̇), H^cl non-increasing;
* the heterogeneous task accepts signed areas mixed with the other types; validation.
"""

from __future__ import annotations

import numpy as np
import pytest

from baselines import Gains, PassivityController
from baselines.reference import closed_loop_force
from baselines.rollout import rollout
from formation_envs import (
    Angle,
    Bearing,
    Displacement,
    Distance,
    Formation,
    SignedArea,
    heterogeneous_v0,
)
from formation_envs.constraints import REGISTRY

FD_STEP = 1e-6


def _shoelace(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    """Oriented area of triangle (a, b, c) by the shoelace formula (counter-clockwise > 0)."""
    x, y = np.array([a[0], b[0], c[0]]), np.array([a[1], b[1], c[1]])
    return 0.5 * float(
        x[0] * y[1] - x[1] * y[0] + x[1] * y[2] - x[2] * y[1] + x[2] * y[0] - x[0] * y[2]
    )


def _points(rng: np.random.Generator, n: int = 5) -> np.ndarray:
    while True:
        pos = rng.uniform(-2.0, 2.0, size=(n, 2))
        gaps = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(n) * 1e9
        if gaps.min() > 0.4:
            return pos


def _area_formation(rng: np.random.Generator) -> Formation:
    triangles = [(0, 1, 2), (1, 3, 2), (2, 3, 4), (4, 0, 2)]
    return Formation.from_shape(_points(rng), [SignedArea(*t) for t in triangles])


def test_registered_after_the_original_types():
    assert list(REGISTRY)[-1] == "signed_area"
    assert REGISTRY["signed_area"] is SignedArea


def test_area_follows_the_convention(rng):
    f = _area_formation(rng)
    g = f.groups["signed_area"]
    q = rng.normal(size=(3, 5, 2))
    e = f.errors(q)["signed_area"]
    for b in range(3):
        for m, c in enumerate(f.constraints):
            area = _shoelace(q[b, c.i], q[b, c.j], q[b, c.k])
            assert e[b, m] == pytest.approx(area - c.target, abs=1e-12)
    # counter-clockwise positive
    ccw = Formation.from_shape(
        np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), [SignedArea(0, 1, 2)]
    )
    assert ccw.constraints[0].target == pytest.approx(0.5)
    assert SignedArea(0, 2, 1).with_target_from(ccw.reference_positions).target == -0.5
    # energy ½e²
    np.testing.assert_allclose(f.energy(q), 0.5 * np.sum(e**2, axis=1), rtol=1e-13)
    np.testing.assert_allclose(g.area(q) - g.target, e)


def test_jacobian_rows_and_finite_differences(rng):
    f = _area_formation(rng)
    q = f.reference_positions + 0.3 * rng.normal(size=(1, 5, 2))
    jac = f.jacobian(q)[0].reshape(len(f.constraints), 5, 2)

    def rot(x):  # R(x, y) = (y, −x), written out independently
        return np.array([x[1], -x[0]])

    p = q[0]
    for m, c in enumerate(f.constraints):
        np.testing.assert_allclose(jac[m, c.i], 0.5 * rot(p[c.j] - p[c.k]), atol=1e-14)
        np.testing.assert_allclose(jac[m, c.j], 0.5 * rot(p[c.k] - p[c.i]), atol=1e-14)
        np.testing.assert_allclose(jac[m, c.k], 0.5 * rot(p[c.i] - p[c.j]), atol=1e-14)
        np.testing.assert_allclose(jac[m].sum(axis=0), 0.0, atol=1e-14)  # translations
    fd = np.empty((len(f.constraints), 10))
    grad_fd = np.empty(10)
    for k in range(10):
        step = np.zeros(10)
        step[k] = FD_STEP
        plus, minus = q + step.reshape(q.shape), q - step.reshape(q.shape)
        fd[:, k] = (f.error_vector(plus) - f.error_vector(minus))[0] / (2 * FD_STEP)
        grad_fd[k] = (f.energy(plus) - f.energy(minus))[0] / (2 * FD_STEP)
    np.testing.assert_allclose(jac.reshape(len(f.constraints), 10), fd, atol=1e-7)
    np.testing.assert_allclose(f.gradient(q)[0].ravel(), grad_fd, atol=1e-7)
    # the control Jacobian is the true one: J q̇
    qdot = rng.normal(size=q.shape)
    jv = f.jacobian_velocity(q, qdot)["signed_area"][0]
    np.testing.assert_allclose(jv, jac.reshape(len(f.constraints), 10) @ qdot.ravel(), atol=1e-13)


def test_invariances(rng):
    f = _area_formation(rng)
    p = f.reference_positions
    theta = 0.7
    rotm = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    assert f.max_error(p)[0] < 1e-12
    assert f.max_error(p @ rotm.T + np.array([3.0, -1.0]))[0] < 1e-12  # rotation, translation
    assert f.max_error(1.5 * p)[0] > 1e-2  # not scaling
    assert f.max_error(p * np.array([-1.0, 1.0]))[0] > 1e-2  # not reflections
    assert f.trivial_motions == 3
    assert not f.scaling_invariant and f.rotation_invariant


def test_rigidity_counts_signed_areas():
    # mixed with bearings the formation loses rotation invariance (and areas kill scaling)
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [0.3, 1.0]])
    mixed = Formation.from_shape(pos, [Bearing(0, 1), SignedArea(0, 1, 2), Distance(1, 2)])
    assert mixed.trivial_motions == 2
    # a single triangle's area leaves it flexible; three distances plus the area are rigid
    assert not Formation.from_shape(pos, [SignedArea(0, 1, 2)]).rigidity().is_rigid
    tri = [Distance(0, 1), Distance(1, 2), Distance(0, 2), SignedArea(0, 1, 2)]
    assert Formation.from_shape(pos, tri).rigidity().is_rigid


@pytest.mark.parametrize(
    ("spec", "dim", "pattern"),
    [
        (SignedArea(0, 1, 2, 1.0), 3, "dim=2"),
        (SignedArea(0, 1, 2, float("nan")), 2, "finite number"),
        (SignedArea(0, 1, 2, [1.0]), 2, "finite number"),
        (SignedArea(0, 1, 2, np.array([1.0, 0.0])), 2, "finite number"),
        (SignedArea(0, 1, 1, 1.0), 2, "distinct agents"),
        (SignedArea(0, 1, 5, 1.0), 2, "out of range"),
    ],
    ids=["3-D", "nan", "list", "ndarray", "repeated member", "index"],
)
def test_bad_signed_area_gets_clear_error(spec, dim, pattern):
    with pytest.raises(ValueError, match=pattern) as info:
        Formation(4, dim, [spec, Distance(0, 3, 1.0)])
    assert "SignedArea(" in str(info.value)


def test_duplicate_triangle_is_rejected():
    with pytest.raises(ValueError, match="duplicate"):
        Formation(3, 2, [SignedArea(0, 1, 2, 0.5), SignedArea(1, 0, 2, -0.5)])


def test_members_observe_the_same_oriented_area():
    f = _mixed()
    env = heterogeneous_v0.parallel_env(formation=f)
    obs, _ = env.reset(seed=0)
    lay = env.unwrapped.layout
    fields = lay.unpack(np.stack(list(obs.values())).astype(float))
    inc = env.unwrapped.engine.sim.obs_builder.inc
    q = env.unwrapped.positions[None]
    areas = f.groups["signed_area"].error(q)[0]
    rows = np.flatnonzero([f.constraints[c].kind == "signed_area" for c in inc.constraint])
    assert len(rows) == 3 * len(areas)  # every member of every triangle
    position = {int(c): m for m, c in enumerate(f._order["signed_area"])}
    seen = fields["error"][inc.agent[rows], inc.slot[rows], 0]
    expected = areas[[position[int(c)] for c in inc.constraint[rows]]]
    np.testing.assert_allclose(seen, expected, atol=1e-6)  # float32 observations


# ------------------------------------------------------------------------ the controller
def _mixed() -> Formation:
    pos = np.array([[0.0, 0.0], [1.2, 0.1], [1.0, 1.1], [-0.1, 1.0], [0.5, 1.9]])
    cons = [
        Distance(0, 1),
        Displacement(1, 2),
        Bearing(2, 3),
        Angle(3, 0, 2),
        SignedArea(0, 1, 3),
        SignedArea(2, 4, 3),
        Distance(0, 2),
        Distance(2, 4),
        Distance(3, 4),
    ]
    return Formation.from_shape(pos, cons)


def test_local_law_is_the_global_passivity_law(rng):
    f = _mixed()
    gains = Gains(D_t=0.7, D_f=1.3, D_d=0.8, D_b=1.7, d_a=2.5, D_s=1.9)
    env = heterogeneous_v0.parallel_env(formation=f, allow_flexible=True)
    env.reset(seed=0)
    ctrl = PassivityController(env, gains, clip=False)
    cfg = env.unwrapped.config
    builder = env.unwrapped.engine.sim.obs_builder
    q = f.reference_positions + 0.3 * rng.normal(size=(4, 5, 2))
    qdot = rng.normal(size=q.shape)
    v = np.broadcast_to(cfg.target_velocity, (4, 2))
    local = ctrl.batch(builder.build(q, qdot, v))
    glob = closed_loop_force(f, q, qdot, cfg.target_velocity, cfg.friction, gains)
    np.testing.assert_allclose(local, glob, atol=1e-12)


def test_heterogeneous_task_with_signed_areas_converges():
    f = _mixed()
    assert f.rigidity().is_rigid
    start = f.reference_positions + np.array(
        [[0.1, -0.1], [0.0, 0.1], [-0.1, 0.0], [0.1, 0.1], [0, 0]]
    )
    env = heterogeneous_v0.parallel_env(formation=f, initial_positions=start, max_steps=600)
    trace = rollout(env, PassivityController(env), [0])[0]
    h = np.array(trace.info["hamiltonian"])
    assert np.all(np.diff(h) <= 1e-9 * max(h[0], 1.0))
    assert trace.info["formation_error"][-1] < 1e-4

"""The constraint-type registry: every registered type is complete and used generically.

Each test iterates over ``formation_envs.constraints.REGISTRY``, so a newly registered type is
checked without editing this file: its group kernels against finite differences, both
observation builders against each other, the observation layout, and the controller's term.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from baselines.passivity import DAMPING_GAIN, Gains
from formation_envs import TASKS, Formation
from formation_envs.constraints import KINDS, REGISTRY, ConstraintGroup, ConstraintSpec
from formation_envs.observation import BASE_KIND_COLUMNS, ObservationBuilder, ObservationLayout

N_AGENTS = 6
FD_STEP = 1e-6


def _spread(rng: np.random.Generator, n: int, dim: int) -> np.ndarray:
    while True:
        pos = rng.uniform(-2.0, 2.0, size=(n, dim))
        gaps = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(n) * 1e9
        if gaps.min() > 0.4:
            return pos


def _blank(kind: str, count: int, n: int = N_AGENTS) -> list[ConstraintSpec]:
    """``count`` target-free constraints of ``kind`` on distinct agent sets."""
    spec = REGISTRY[kind]
    sets = itertools.combinations(range(n), len(spec.member_fields))
    return [spec(*m) for m in itertools.islice(sets, count)]


def _every_type(rng: np.random.Generator) -> Formation:
    """A 2-D formation with three constraints of every registered type."""
    cons = [c for kind in REGISTRY for c in _blank(kind, 3)]
    return Formation.from_shape(_spread(rng, N_AGENTS, 2), cons)


def test_registry_is_complete():
    assert KINDS == tuple(REGISTRY)
    assert KINDS[:BASE_KIND_COLUMNS] == ("displacement", "distance", "bearing", "angle")
    for kind, spec in REGISTRY.items():
        assert spec.kind == kind
        assert issubclass(spec, ConstraintSpec)
        assert issubclass(spec.group_type, ConstraintGroup)
        assert spec.group_type.spec_type is spec
        assert spec.energy_weight > 0
        assert callable(spec.error_kernel) and callable(spec.force_kernel)
        assert isinstance(Gains().damping(kind), float)
        assert DAMPING_GAIN[kind] in Gains.__dataclass_fields__


@pytest.mark.parametrize("kind", list(REGISTRY))
def test_group_kernels_against_finite_differences(kind, rng):
    dim = REGISTRY[kind].dims[-1]
    f = Formation.from_shape(_spread(rng, N_AGENTS, dim), _blank(kind, 4))
    g = f.groups[kind]
    q = f.reference_positions + 0.2 * rng.normal(size=(1, N_AGENTS, dim))
    qdot = rng.normal(size=q.shape)
    n = N_AGENTS * dim
    jac = g.true_jacobian(q, N_AGENTS)[0]
    fd = np.empty_like(jac)
    energy_fd = np.empty(n)
    for k in range(n):
        step = np.zeros(n)
        step[k] = FD_STEP
        plus, minus = (q + s.reshape(q.shape) for s in (step, -step))
        fd[:, k] = (g.error(plus) - g.error(minus)).reshape(-1) / (2 * FD_STEP)
        energy_fd[k] = (g.energy(plus) - g.energy(minus))[0] / (2 * FD_STEP)
    np.testing.assert_allclose(jac, fd, atol=1e-6)
    # the kernels' gradient Jᵀe is the gradient of the energy
    grad = g.jacobian_transpose(q, g.error(q), N_AGENTS).reshape(-1)
    np.testing.assert_allclose(grad, energy_fd, atol=1e-6)
    # J q̇ is the true Jacobian times q̇ up to the type's constant factor (2 for distances)
    jv = g.jacobian_velocity(q, qdot).reshape(-1)
    true = jac @ qdot.reshape(-1)
    ratio = np.linalg.norm(true) / np.linalg.norm(jv)
    assert ratio == pytest.approx(round(ratio), rel=1e-9)
    np.testing.assert_allclose(jv * round(ratio), true, atol=1e-8)
    # Jᵀ is the adjoint of J: <J q̇, w> = <q̇, Jᵀ w>
    w = rng.normal(size=g.error(q).shape)
    lhs = np.sum(jv.reshape(w.shape) * w)
    rhs = np.sum(qdot * g.jacobian_transpose(q, w, N_AGENTS))
    assert lhs == pytest.approx(rhs, rel=1e-10)


def test_fast_and_generic_observation_builders_agree_for_every_type(rng):
    f = _every_type(rng)
    ob = ObservationBuilder(f)
    for bsz in (3, 70):  # slot by slot, and (when the layout allows) batch-last
        q = f.reference_positions + 0.3 * rng.normal(size=(bsz, N_AGENTS, 2))
        qdot = rng.normal(size=q.shape)
        v = rng.normal(size=(bsz, 2))
        np.testing.assert_array_equal(ob.build(q, qdot, v), ob.build_generic(q, qdot, v))


def test_layout_one_hot():
    # formations of the original types keep the v0 width, whatever is registered
    for task in TASKS.values():
        for ex in task.presets.values():
            lay = ObservationBuilder(ex.formation).layout
            if set(ex.formation.kinds) <= set(KINDS[:BASE_KIND_COLUMNS]):
                assert lay.n_kinds == BASE_KIND_COLUMNS
                assert lay.slot_size == 2 + BASE_KIND_COLUMNS + 6 * ex.formation.dim
    # the one-hot names each slot's type
    f = _every_type(np.random.default_rng(0))
    ob = ObservationBuilder(f)
    lay = ob.layout
    assert lay.n_kinds == len(KINDS) and lay.kinds == KINDS
    obs = ob.build_generic(
        f.reference_positions[None], np.zeros((1, N_AGENTS, 2)), np.zeros((1, 2))
    )
    fields = lay.unpack(obs)
    inc = ob.inc
    onehot = fields["kind"][0, inc.agent, inc.slot]
    expected = [KINDS.index(f.constraints[c].kind) for c in inc.constraint]
    np.testing.assert_array_equal(np.argmax(onehot, axis=-1), expected)
    np.testing.assert_array_equal(onehot.sum(axis=-1), 1.0)


@pytest.mark.parametrize("n_kinds", [BASE_KIND_COLUMNS - 1, len(KINDS) + 1])
def test_layout_rejects_impossible_one_hot_widths(n_kinds):
    with pytest.raises(ValueError, match="n_kinds"):
        ObservationLayout(2, 3, n_kinds)

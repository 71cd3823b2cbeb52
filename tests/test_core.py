"""The simulator's compiled fused pass: within round-off of the numpy reference, the same
numbers on any number of threads, the observations it keeps are handed over once, and its
finiteness flags are exact."""

from __future__ import annotations

import warnings

import numba
import numpy as np
import oracle
import pytest

from formation_envs import TASKS, kernels_numba
from formation_envs.config import make_config
from formation_envs.core import MEASURED_KEYS, FormationSim, all_finite, default_threads
from formation_envs.errors import ConfigError
from formation_envs.shapes import ring, triangulated


def _sim(config, bsz: int, threads: int, rng: np.random.Generator) -> FormationSim:
    """B copies of ``config``'s plant in a random state (heterogeneous masses: no shortcut)."""
    n, d = config.n_agents, config.dim
    sim = FormationSim(
        config.formation,
        rng.uniform(0.5, 2.0, (bsz, n)),
        rng.uniform(0.0, 1.0, (bsz, n)),
        rng.normal(size=(bsz, d)),
        config.dt,
        threads=threads,
    )
    return sim


def _state(config, bsz: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    shape = (bsz, config.n_agents, config.dim)
    target = np.asarray(config.formation.reference_positions)
    return target + 0.3 * rng.normal(size=shape), rng.normal(size=shape)


@pytest.fixture
def parallel(monkeypatch) -> None:
    """Every batch of ≥ 2 copies takes the kernel's parallel path."""
    monkeypatch.setattr(kernels_numba, "PARALLEL_MIN_COPIES", 2)


def _measure(sim: FormationSim, dtype) -> tuple[dict[str, np.ndarray], np.ndarray]:
    sim.measure(dtype)
    return sim.infos(), sim.observations(dtype)


def _formations():
    """Every task's default formation, plus large-N ones (the all-pairs and sweep paths)."""
    cases = [(t, make_config(t)) for t in sorted(TASKS)]
    cases.append(("ring40", make_config("displacement", formation=ring(40, "displacement"))))
    cases.append(("lattice150", make_config("distance", formation=triangulated(150))))
    return cases


@pytest.mark.parametrize(("name", "config"), _formations(), ids=[c[0] for c in _formations()])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_fused_pass_equals_the_numpy_reference(name, config, dtype, parallel):
    """37 copies on 1, 2 and 3 threads: the same numbers, bit for bit, whatever the threads;
    within round-off of the numpy reference (tests/oracle.py), infos, |e| and observations."""
    rng = np.random.default_rng(zlib_seed(name))
    bsz = 37
    q, qdot = _state(config, bsz, rng)
    sims = {th: _sim(config, bsz, th, np.random.default_rng(1)) for th in (1, 2, 3)}
    for sim in sims.values():
        sim.set_state(q, qdot)
    want_infos, want_obs = _measure(sims[1], dtype)
    for th in (2, 3):
        infos, obs = _measure(sims[th], dtype)
        for key in MEASURED_KEYS:
            np.testing.assert_array_equal(infos[key], want_infos[key], err_msg=key)
        np.testing.assert_array_equal(obs, want_obs)
    oracle.assert_matches(sims[1], want_obs)
    # the quantities of a fresh state, each asked for alone: the same numbers
    alone = _sim(config, bsz, 1, np.random.default_rng(1))
    alone.set_state(q, qdot)
    assert np.array_equal(alone.hamiltonian(), want_infos["hamiltonian"])
    assert np.array_equal(alone.formation_error(), want_infos["formation_error"])
    assert np.array_equal(alone.velocity_error(), want_infos["velocity_error"])
    assert np.array_equal(alone.min_distance(), want_infos["min_distance"])
    assert np.array_equal(alone.min_constraint_distance(), want_infos["min_constraint_distance"])
    some = np.array([3, 0, 36])
    np.testing.assert_array_equal(alone.observations(dtype, index=some), want_obs[some])


def make_engine_threads(config) -> int:
    from formation_envs.engine import Engine

    return Engine(config, 2).sim.threads


def zlib_seed(name: str) -> int:
    import zlib

    return zlib.crc32(name.encode())


def test_independent_references_of_the_infos(parallel):
    """Distance task, parallel pass over 300 copies: H^cl, the errors and both distances
    against direct numpy formulas written from the definitions (all pairs)."""
    config = make_config("distance")
    rng = np.random.default_rng(3)
    bsz = 300
    sim = _sim(config, bsz, 2, rng)
    q, qdot = _state(config, bsz, rng)
    sim.set_state(q, qdot)
    infos = sim.infos()
    cons = config.formation.constraints
    tail = np.array([c.tail for c in cons])
    head = np.array([c.head for c in cons])
    target = np.array([c.target for c in cons])
    e = np.sum((q[:, head] - q[:, tail]) ** 2, axis=-1) - target**2  # |z|² − d*²
    xi = qdot - sim.target_velocity[:, None, :]
    kinetic = 0.5 * np.sum(sim.masses * np.sum(xi**2, axis=-1), axis=1)
    np.testing.assert_allclose(infos["hamiltonian"], kinetic + 0.25 * np.sum(e**2, 1), rtol=1e-12)
    np.testing.assert_allclose(infos["formation_error"], np.abs(e).max(axis=1), rtol=1e-12)
    np.testing.assert_allclose(
        infos["velocity_error"], np.linalg.norm(xi, axis=-1).max(axis=1), rtol=1e-12
    )
    i, j = np.triu_indices(config.n_agents, 1)
    pair = np.linalg.norm(q[:, j] - q[:, i], axis=-1)
    np.testing.assert_allclose(infos["min_distance"], pair.min(axis=1), rtol=1e-12)
    edge = np.linalg.norm(q[:, head] - q[:, tail], axis=-1)
    np.testing.assert_allclose(infos["min_constraint_distance"], edge.min(axis=1), rtol=1e-12)


def test_observations_are_handed_over_once():
    """The kept observations go to one caller; writing into them never changes a later call."""
    config = make_config("bearing")
    rng = np.random.default_rng(0)
    sim = _sim(config, 4, 1, rng)
    sim.set_state(*_state(config, 4, rng))
    first = sim.observations(np.float32)
    want = first.copy()
    first[...] = 7.0
    again = sim.observations(np.float32)
    assert again is not first
    np.testing.assert_array_equal(again, want)
    np.testing.assert_array_equal(sim.observations(np.float64).astype(np.float32), want)


def test_constraint_errors_are_computed_once_per_state():
    """sim.constraint_errors() is Formation.constraint_errors of the current state, shared and
    read-only until the state changes."""
    config = make_config("distance")
    rng = np.random.default_rng(0)
    sim = _sim(config, 4, 1, rng)
    sim.set_state(*_state(config, 4, rng))
    first = sim.constraint_errors()
    np.testing.assert_array_equal(first, config.formation.constraint_errors(sim.q))
    assert sim.constraint_errors() is first and not first.flags.writeable
    sim.step(np.ones((4, config.n_agents, config.dim)))
    moved = sim.constraint_errors()
    assert moved is not first
    np.testing.assert_array_equal(moved, config.formation.constraint_errors(sim.q))


@pytest.mark.parametrize("threads", [1, 3])
def test_observation_finiteness_flag_is_exact(threads, parallel):
    """A float64 state that overflows float32 (or a NaN) in one copy makes the flag False."""
    config = make_config("distance")
    rng = np.random.default_rng(5)
    sim = _sim(config, 6, threads, rng)
    q, qdot = _state(config, 6, rng)
    sim.set_state(q, qdot)
    sim.measure(np.float32)
    obs = sim.observations(np.float32)
    assert sim.observations_finite(obs)
    qdot[4, 2, 0] = 1e39  # finite in float64, inf in float32
    sim.set_state(q, qdot)
    with np.errstate(over="ignore"), warnings.catch_warnings():
        warnings.simplefilter("error")  # compiled: no numpy warning
        sim.measure(np.float32)
    obs = sim.observations(np.float32)
    assert not np.isfinite(obs).all() and not sim.observations_finite(obs)
    assert not sim.observations_finite(obs.copy())  # an array of its own: checked directly


def test_all_finite_is_exact():
    x = np.ones((5, 4, 3), dtype=np.float32)
    assert all_finite(x)
    big = np.full((4, 4), 3e38, dtype=np.float32)  # finite entries whose sum overflows
    assert all_finite(big)
    for bad in (np.nan, np.inf, -np.inf):
        y = x.copy()
        y[3, 1, 2] = bad
        assert not all_finite(y)
    z = big.copy()
    z[0, 0] = np.nan
    assert not all_finite(z)


def test_threads_default_and_validation():
    assert default_threads() == numba.config.NUMBA_NUM_THREADS
    config = make_config("distance")
    assert make_engine_threads(config) == default_threads()
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ConfigError, match="threads"):
            _sim(config, 2, bad, np.random.default_rng(0))


def test_backend_switch_is_gone():
    """One engine: ``backend=`` is an unknown argument with a clear message."""
    from formation_envs.engine import Engine
    from formation_envs.vector import FormationVectorEnv

    with pytest.raises(TypeError, match="backend"):
        Engine(make_config("distance"), 2, backend="numpy")
    with pytest.raises(TypeError, match="unknown keyword argument 'backend'"):
        FormationVectorEnv("distance", 2, backend="numpy")

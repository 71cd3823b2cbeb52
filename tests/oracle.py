"""The numpy reference of the simulator's compiled fused pass: every info quantity and the
observations of a state from the numpy formation and observation code, written independently
of the kernels (the tests compare them within rounding, ``RTOL``)."""

from __future__ import annotations

import numpy as np

from formation_envs.core import FormationSim, _Measured
from formation_envs.dynamics import ZOHCoefficients, closed_loop_hamiltonian, zoh_apply
from formation_envs.engine import Engine

#: Relative tolerance between the compiled pass and this reference (round-off only).
RTOL = 1e-12


def _pair_min(q: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    diff = q[:, pairs[:, 1]] - q[:, pairs[:, 0]]
    return np.sqrt(np.min(np.sum(diff * diff, axis=-1), axis=1))


def infos(sim: FormationSim) -> dict[str, np.ndarray]:
    """H^cl, max |e|, max |ξ|, the smallest distance of all pairs and of the sensing pairs."""
    f, q = sim.formation, np.asarray(sim.q)
    xi = np.asarray(sim.qdot) - np.asarray(sim.target_velocity)[:, None, :]
    xi2 = np.sum(xi * xi, axis=-1)
    n = f.n_agents
    every = np.stack(np.triu_indices(n, 1), axis=1)
    return {
        "hamiltonian": closed_loop_hamiltonian(np.asarray(sim.masses), xi2, f.energy(q)),
        "formation_error": np.max(f.constraint_errors(q), axis=1),
        "velocity_error": np.sqrt(np.max(xi2, axis=1)),
        "min_distance": _pair_min(q, every),
        "min_constraint_distance": _pair_min(q, f.sensing_pairs),
    }


def observations(sim: FormationSim) -> np.ndarray:
    """Every agent's observation (B, N, size) in float64, by the generic numpy builder."""
    return sim.obs_builder.build_generic(sim.q, sim.qdot, sim.target_velocity)


def assert_matches(sim: FormationSim, obs: np.ndarray | None = None, rtol: float = RTOL) -> None:
    """The simulator's infos (and ``obs``, if given) equal the numpy reference within
    ``rtol`` (float32 observations: within float32 rounding)."""
    got = sim.infos()
    for key, want in infos(sim).items():
        np.testing.assert_allclose(got[key], want, rtol=rtol, atol=1e-12, err_msg=key)
    np.testing.assert_allclose(
        sim.constraint_errors(), sim.formation.constraint_errors(sim.q), rtol=rtol, atol=1e-12
    )
    if obs is not None:
        want = observations(sim)
        tol = rtol if obs.dtype == np.float64 else 1e-6
        np.testing.assert_allclose(obs, want.astype(obs.dtype), rtol=tol, atol=tol)


class NumpySim(FormationSim):
    """A :class:`FormationSim` whose step and fused pass are the numpy reference: the ZOH
    step of :func:`~formation_envs.dynamics.zoh_apply`, :func:`infos`, the numpy
    observation builder and ``Formation.constraint_errors``."""

    def step(self, force: np.ndarray) -> None:
        if self._zoh is None:
            self._zoh = ZOHCoefficients.from_params(self._masses, self._friction, self.dt)
        self._memo = self._step_finite = None
        self._q, self._qdot = zoh_apply(self._q, self._qdot, force, self._zoh)

    def measure(self, obs_dtype=np.float32) -> None:
        m = self._memo
        if m is None:
            m = self._memo = _Measured()
        with np.errstate(all="ignore"):
            if m.info_values is None:
                m.info_values = infos(self)
                m.cerr = self.formation.constraint_errors(self._q)
                m.cerr.flags.writeable = False
            if obs_dtype is not None and (m.obs is None or m.obs.dtype != obs_dtype):
                obs = self.obs_builder.build(
                    self._q, self._qdot, self._target_velocity, dtype=obs_dtype
                )
                m.obs = m.obs_built = obs
                m.obs_finite = bool(np.isfinite(obs).all())

    def observations(self, dtype=np.float64, index=None) -> np.ndarray:
        if index is None:
            return super().observations(dtype)
        q, qdot, v = self._q[index], self._qdot[index], self._target_velocity[index]
        return self.obs_builder.build(q, qdot, v, dtype=dtype)


def reference_engine(config, num_envs: int, **kwargs) -> Engine:
    """An :class:`Engine` that runs the numpy reference everywhere: :class:`NumpySim` and the
    conditions' numpy path (the same counter-based draws)."""
    eng = Engine(config, num_envs, **kwargs)
    eng.sim.__class__ = NumpySim
    if eng.perturb is not None:
        eng.perturb.backend = "numpy"
    return eng


def assert_close(a: list[np.ndarray], b: list[np.ndarray], rtol: float = RTOL) -> None:
    """Two recorded runs agree entry by entry within ``rtol`` (dtypes equal, NaN = NaN)."""
    assert len(a) == len(b)
    for k, (x, y) in enumerate(zip(a, b, strict=True)):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype, k
        if x.dtype.kind in "biu":
            np.testing.assert_array_equal(x, y, err_msg=f"output {k}")
        else:
            np.testing.assert_allclose(x, y, rtol=rtol, atol=0, err_msg=f"output {k}")

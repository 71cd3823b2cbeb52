"""The numpy reference of the simulator's compiled fused pass: every info quantity and the
observations of a state from the numpy formation and observation code, written independently
of the kernels (the tests compare them within rounding, ``RTOL``)."""

from __future__ import annotations

import numpy as np

from formation_envs.core import FormationSim, _Measured
from formation_envs.dynamics import ZOHCoefficients, closed_loop_hamiltonian, zoh_apply
from formation_envs.engine import Engine
from formation_envs.kernels_numba import ALL_PAIRS_MAX, NOT_PAIRED
from formation_envs.perturbations import Perturbations, saturate

#: Relative tolerance between the compiled pass and this reference (round-off only).
RTOL = 1e-12


def _pair_min(q: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    diff = q[:, pairs[:, 1]] - q[:, pairs[:, 0]]
    return np.sqrt(np.min(np.sum(diff * diff, axis=-1), axis=1))


def _closest(q: np.ndarray, pairs: np.ndarray) -> dict[str, np.ndarray]:
    """The closest pair (i < j, the first in row-major order; NaN distances never count) as
    floats, (−1, −1) without one; ``NOT_PAIRED`` above the all-pairs size."""
    bsz, n = q.shape[:2]
    if n > ALL_PAIRS_MAX or not len(pairs):
        fill = np.full(bsz, float(NOT_PAIRED if n > ALL_PAIRS_MAX else -1))
        return {"closest_i": fill, "closest_j": fill.copy()}
    diff = q[:, pairs[:, 1]] - q[:, pairs[:, 0]]
    d2 = np.sum(diff * diff, axis=-1)
    d2 = np.where(np.isnan(d2), np.inf, d2)
    k = np.argmin(d2, axis=1)
    found = np.isfinite(d2[np.arange(bsz), k])
    i = np.where(found, pairs[k, 0], -1).astype(float)
    j = np.where(found, pairs[k, 1], -1).astype(float)
    return {"closest_i": i, "closest_j": j}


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
        **_closest(q, every),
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


class NumpyPerturbations(Perturbations):
    """:class:`Perturbations` whose actuators, gust and delay update, observations and
    failure-aware infos are numpy (the same counter-based draws as the compiled runtime)."""

    def actuate(self, force: np.ndarray, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cond = self.cond
        if cond.saturates:
            applied, sat = saturate(force, cond.force_limit, cond.force_limit_kind)
        else:
            applied, sat = force, np.zeros(force.shape[:2], dtype=bool)
        if cond.fails:
            failed = self.failed(steps)
            applied = np.where(failed[..., None], 0.0, applied)
            sat = sat & ~failed
        return applied, sat

    def _step_fields(self, sim: FormationSim, draws: np.ndarray) -> None:
        cond = self.cond
        if self._gust_size:
            a, b = self.ou
            g = draws[:, : self._gust_size].reshape(self.gust.shape)
            self.gust = a * self.gust + b * g
        if cond.disturbed:
            self.disturbance = self.wind + self.gust
        if cond.delayed:
            self._head = (self._head + 1) % (cond.delay_steps + 1)
            self._q_hist[self._head] = sim.q
            self._v_hist[self._head] = sim.qdot

    def observe(self, sim: FormationSim, steps: np.ndarray, dtype=np.float64) -> np.ndarray:
        cond, lay, inc = self.cond, self.builder.layout, self.builder.inc
        qm, vm = self.measured_state(sim)
        r1, w1, r2, w2 = self.builder.relative(qm, vm)
        bsz, d, p = sim.q.shape[0], self.d, self.n_pairs
        if cond.noisy:
            pn = np.zeros((bsz, 2, p + 1, d))  # row P stays 0: no measurement (r2 of an edge)
            pn[:, :, :p] = self._noise[:, : 2 * p * d].reshape(bsz, 2, p, d)
            pn = cond.obs_noise_std * pn
            n1, n2 = pn.take(self._pair1, axis=2), pn.take(self._pair2, axis=2)
            r1, w1 = r1 + n1[:, 0], w1 + n1[:, 1]
            r2, w2 = r2 + n2[:, 0], w2 + n2[:, 1]
        obs = self.builder.build_generic(qm, sim.qdot, sim.target_velocity, (r1, w1, r2, w2))
        failed = self.failed(steps) if cond.fails else None
        masked = failed is not None and bool(failed.any())
        if masked:  # constraints of a failed agent drop out of its members' slots
            slots = obs[..., lay.slots].reshape(bsz, self.n, lay.max_degree, lay.slot_size)
            slots[:, inc.agent, inc.slot] *= self.active(failed)[:, inc.constraint, None]
            obs[..., lay.slots] = slots.reshape(bsz, self.n, -1)
        if cond.noisy:
            own = self._noise[:, 2 * p * d :].reshape(bsz, self.n, d)
            obs[..., lay.velocity_error] += cond.obs_noise_std * own
        if masked and cond.failure.mode == "removed":
            obs[failed] = 0.0
        return obs.astype(dtype, copy=False)

    def update_infos(self, infos, sim: FormationSim, steps: np.ndarray, sat: np.ndarray) -> None:
        cond = self.cond
        if cond.saturates:
            infos["saturation"] = np.mean(sat, axis=1)
        if not cond.fails:
            return
        failed = self.failed(steps)
        any_failed = failed.any(axis=1)
        infos["failed_agent"] = np.where(any_failed, self.fail_agent, -1).astype(float)
        if not any_failed.any():
            return
        active = self.active(failed)
        err = sim.constraint_errors()
        alive = ~failed
        xi = sim.qdot - sim.target_velocity[:, None, :]
        xi2 = np.einsum("bni,bni->bn", xi, xi) * alive
        energy = np.sum(active * self.energy_w * err**2, axis=1)
        ham = closed_loop_hamiltonian(sim.masses, xi2, energy)
        ferr = np.max(np.where(active, err, 0.0), axis=1)
        verr = np.sqrt(np.max(xi2, axis=1))
        pair_active = (active.astype(np.int64) @ self._pair_member.T.astype(np.int64)) > 0
        cdist = np.min(np.where(pair_active, _pair_dist(sim.q, self._sensing), np.inf), axis=1)
        if cond.failure.mode == "removed":
            i, j = self._all_pairs
            both = alive[:, i] & alive[:, j]
            mdist = np.min(np.where(both, _pair_dist(sim.q, self._all_pairs), np.inf), axis=1)
        else:
            mdist = infos["min_distance"]
        for key, val in (
            ("hamiltonian", ham),
            ("formation_error", ferr),
            ("velocity_error", verr),
            ("min_distance", mdist),
            ("min_constraint_distance", cdist),
        ):
            infos[key] = np.where(any_failed, val, infos[key])


def _pair_dist(q: np.ndarray, pairs: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    i, j = pairs
    diff = q[:, j] - q[:, i]
    return np.sqrt(np.einsum("bpi,bpi->bp", diff, diff))


def reference_engine(config, num_envs: int, **kwargs) -> Engine:
    """An :class:`Engine` that runs the numpy reference everywhere: :class:`NumpySim` and
    :class:`NumpyPerturbations` (the same counter-based draws)."""
    eng = Engine(config, num_envs, **kwargs)
    eng.sim.__class__ = NumpySim
    if eng.perturb is not None:
        eng.perturb.__class__ = NumpyPerturbations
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

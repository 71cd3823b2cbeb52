"""Sampled-data stability of the passivity baseline: the largest stable control period.

The environment holds each force over one control period dt (zero-order hold), so the
continuous-time guarantee Ḣ^cl ≤ 0 of the baseline (docs/theory.md §3) does not bound dt. This
module computes the bound of docs/theory.md §7:

1. Linearise the closed loop u = u^base(q, q̇) (:func:`baselines.reference.closed_loop_force`)
   at the target shape q* moving with v*: δu = K δq + C δq̇. K and C come from central finite
   differences of the force (one batched call for all 4dN perturbations, so every constraint
   type is covered without type-specific Jacobians; the force is affine in q̇ and a low-order
   polynomial/rational in q, so the differences are accurate to ~1e-10).
2. Discretise exactly: the plant m q̈ = −D^r q̇ + u is linear and u is held over dt, so with the
   ZOH coefficients (e^{−a dt}, φ₁, φ₂) of :mod:`formation_envs.dynamics`, a = D^r/m,

       x_{k+1} = Φ(dt) x_k,   Φ = [[I, φ₁ I], [0, e^{−a dt} I]] + [[φ₂/m], [φ₁/m]] [K  C].

3. Drop the neutral directions, the ones with eigenvalue exactly 1 for every dt: position
   offsets along the motions that leave every constraint unchanged (translations, and the
   rotations/scalings of the types invariant to them; the flexes too, if the formation is not
   rigid) and uniform drifts along them that nothing damps (only when D^t and D^r vanish there).
   Velocity translations are damped by D^t, so they are *not* neutral and stay in. Φ leaves the
   neutral subspace N invariant, so the remaining eigenvalues are those of Qᵀ Φ Q with Q an
   orthonormal basis of N^⊥.
4. Search: ρ(dt) = spectral radius of Qᵀ Φ(dt) Q is not monotone in dt in general, so scan a
   log grid upwards from far below the fastest continuous-time mode, stop at the first grid
   point with ρ ≥ 1 and bisect (in log dt) between it and the previous, stable, point. The
   result is the first crossing: a larger stable window, if any, is ignored.

:func:`max_stable_dt` costs a few dense eigenvalue problems of size 2dN (a second or
few for 100 agents in the plane).
"""

from __future__ import annotations

import warnings
from functools import lru_cache

import numpy as np

from baselines.gains import Gains
from baselines.reference import closed_loop_force
from formation_envs.config import _per_agent
from formation_envs.dynamics import zoh_coefficients
from formation_envs.errors import SampledDataStabilityWarning  # noqa: F401 (re-exported)
from formation_envs.formation import _INVARIANCE, RANK_RTOL, Formation

Array = np.ndarray

#: Grid points per decade of the scan for the first unstable control period.
GRID_PER_DECADE = 4
#: The scan covers [10^-a, 10^b] / (a bound on the fastest continuous-time rate).
GRID_DECADES = (3, 4)
#: :class:`~baselines.passivity.PassivityController` checks its env's dt only up to this many
#: degrees of freedom dN (the bound costs dense eigenvalue problems of size 2dN).
CHECK_MAX_DOF = 200
#: Relative accuracy of the bound (the returned period is stable, within this of the crossing).
DT_RTOL = 1e-6
#: Relative finite-difference step of the linearisation (times the formation's length scale).
FD_STEP = 1e-5


def linearise(
    formation: Formation,
    gains: Gains,
    masses: Array,
    friction: Array,
    target_velocity: Array,
) -> tuple[Array, Array]:
    """Stiffness K = ∂u/∂q and damping C = ∂u/∂q̇ of the baseline at (q*, 1 ⊗ v*), each (dN, dN).

    Central differences of :func:`~baselines.reference.closed_loop_force`, all columns in one
    batched call (4dN copies of the formation).
    """
    n, d = formation.n_agents, formation.dim
    dof = n * d
    ref = formation.reference_positions
    scale = float(np.mean(np.linalg.norm(np.diff(ref[formation.sensing_pairs], axis=1), axis=-1)))
    h = FD_STEP * max(scale, 1e-300)
    eye = np.eye(dof).reshape(dof, n, d) * h
    zero = np.zeros_like(eye)
    q = ref + np.concatenate([eye, -eye, zero, zero])
    qdot = target_velocity + np.concatenate([zero, zero, eye, -eye])
    u = closed_loop_force(formation, q, qdot, target_velocity, friction, gains).reshape(4, dof, dof)
    stiffness = (u[0] - u[1]).T / (2 * h)  # column k: ∂u/∂q_k
    damping = (u[2] - u[3]).T / (2 * h)
    return stiffness, damping


def _null_space(matrix: Array, tol: float) -> Array:
    """Orthonormal basis of the null space: right singular vectors with σ ≤ ``tol``."""
    if matrix.shape[1] == 0:
        return matrix[:0].T
    _, sv, vt = np.linalg.svd(matrix)
    return vt[int(np.sum(sv > tol)) :].T


def neutral_subspace(
    formation: Formation, stiffness: Array, damping: Array, friction: Array
) -> Array:
    """Orthonormal basis (2dN, t) of the directions with eigenvalue exactly 1 (step 3 above).

    Positions: the trivial motions of the formation (``Formation._trivial_basis``) or, if it is
    not rigid, the whole null space of its rigidity matrix. Velocities: those of them that
    neither D^t, the formation damping nor D^r damp ((C − D^r) b = 0), i.e. steady drifts.
    """
    d = formation.dim
    ref = formation.reference_positions
    if formation.rigidity().is_rigid:
        positions = formation._trivial_basis(ref)
    else:
        jac = formation.jacobian(ref)[0]
        positions = _null_space(jac, RANK_RTOL * max(np.linalg.norm(jac, 2), 1.0))
    undamped = (damping - np.diag(np.repeat(friction, d))) @ positions
    size = max(float(np.max(np.abs(damping), initial=0.0)), 1.0)
    velocities = positions @ _null_space(undamped, 1e-6 * size)  # above the FD noise
    dof = positions.shape[0]
    t_pos = positions.shape[1]
    basis = np.zeros((2 * dof, t_pos + velocities.shape[1]))
    basis[:dof, :t_pos] = positions
    basis[dof:, t_pos:] = velocities
    return np.linalg.qr(basis)[0] if basis.shape[1] else basis


class _Loop:
    """Φ(dt) restricted to the complement of the neutral subspace, for repeated evaluation."""

    def __init__(
        self, formation: Formation, gains: Gains, masses: Array, friction: Array, v: Array
    ):
        d = formation.dim
        self.masses, self.friction = masses, friction
        stiffness, damping = linearise(formation, gains, masses, friction, v)
        self.gain = np.concatenate([stiffness, damping], axis=1)  # δu = [K C] x
        neutral = neutral_subspace(formation, stiffness, damping, friction)
        full = np.linalg.qr(neutral, mode="complete")[0] if neutral.shape[1] else None
        dof2 = 2 * stiffness.shape[0]
        self.q = np.eye(dof2) if full is None else full[:, neutral.shape[1] :]
        self.d = d
        # a bound on the fastest continuous-time rate (∞-norm of [[0, I], [K/m, (C − D^r)/m]]),
        # which sets where the scan starts
        minv = 1.0 / np.repeat(masses, d)
        drift = damping - np.diag(np.repeat(friction, d))
        rows = np.abs(stiffness).sum(axis=1) + np.abs(drift).sum(axis=1)
        self.rate = float(np.max(minv * rows, initial=0.0)) or 1.0

    def radius(self, dt: float) -> float:
        """Spectral radius of Φ(dt) on the non-neutral directions."""
        decay, phi1, phi2 = (
            np.repeat(c, self.d)
            for c in zoh_coefficients(friction=self.friction, masses=self.masses, dt=dt)
        )
        minv = 1.0 / np.repeat(self.masses, self.d)
        dof = decay.shape[0]
        phi = np.zeros((2 * dof, 2 * dof))
        phi[np.arange(dof), np.arange(dof)] = 1.0
        phi[np.arange(dof), dof + np.arange(dof)] = phi1
        phi[dof + np.arange(dof), dof + np.arange(dof)] = decay
        phi[:dof] += (phi2 * minv)[:, None] * self.gain
        phi[dof:] += (phi1 * minv)[:, None] * self.gain
        reduced = self.q.T @ phi @ self.q
        return float(np.max(np.abs(np.linalg.eigvals(reduced)), initial=0.0))


def _mean_sensed_length(formation: Formation, pos: Array) -> float:
    i, j = formation.sensing_pairs.T
    return float(np.mean(np.linalg.norm(pos[j] - pos[i], axis=1)))


def _resolve(config_or_formation, masses, friction, target_velocity, size):
    start = None
    if isinstance(config_or_formation, Formation):
        formation = config_or_formation
        cfg_m, cfg_f, cfg_v = None, None, None
    elif isinstance(getattr(config_or_formation, "formation", None), Formation):
        cfg = config_or_formation
        formation = cfg.formation
        cfg_m, cfg_f, cfg_v = cfg.masses, cfg.friction, cfg.target_velocity
        start = getattr(cfg, "initial_positions", None)
    else:
        raise TypeError(
            "config_or_formation must be a formation_envs.Formation or an env config "
            f"(env.unwrapped.config), got {type(config_or_formation).__name__}"
        )
    n, d = formation.n_agents, formation.dim
    m = _per_agent("masses", cfg_m if masses is None else masses, n, 1.0, positive=True)
    fr = _per_agent("friction", cfg_f if friction is None else friction, n, 0.0, positive=False)
    v = cfg_v if target_velocity is None else target_velocity
    v = np.zeros(d) if v is None else np.asarray(v, dtype=float)
    if v.shape != (d,) or not np.all(np.isfinite(v)):
        raise ValueError(f"target_velocity must be {d} finite numbers, got {target_velocity!r}")
    factor = 1.0
    if _scale_free(formation):
        reference = _mean_sensed_length(formation, formation.reference_positions)
        if size is None and start is not None:
            size = _mean_sensed_length(formation, np.asarray(start, dtype=float))
        if size is not None:
            if not (np.isfinite(size) and size > 0):
                raise ValueError(f"size must be a finite number > 0, got {size!r}")
            factor = float(size) / reference
    return formation, m, fr, v, factor


def _scale_free(formation: Formation) -> bool:
    """Every constraint is invariant to scaling (bearings and angles): the shape has no size."""
    return all(_INVARIANCE[k][1] for k in formation.kinds)


def max_stable_dt(
    config_or_formation,
    gains: Gains | None = None,
    masses: Array | float | None = None,
    friction: Array | float | None = None,
    *,
    target_velocity: Array | None = None,
    size: float | None = None,
) -> float:
    """The largest control period at which the sampled closed loop is stable (docs/theory.md §7).

    The spectral radius of the exact zero-order-hold closed loop, linearised at the target shape
    moving with v*, on the non-neutral directions, stays < 1 for every dt below the returned
    value (the first crossing of 1; see the module docstring for the method).

    Args:
        config_or_formation: a :class:`~formation_envs.Formation` or an env config
            (``env.unwrapped.config``: its formation, nominal m_i, D^r_i and v*).
        gains: the baseline's :class:`~baselines.gains.Gains` (paper values by default).
        masses: m_i, a number or (N,) (default: the config's, else 1).
        friction: D^r_i ≥ 0, a number or (N,) (default: the config's, else 0).
        target_velocity: v* (default: the config's, else 0; the bound does not depend on it for
            translation-invariant constraints).
        size: for scale-free formations (bearings and angles only, whose stiffness falls as
            1/size²), the mean length of the sensed pairs at which to linearise (default: that
            of the config's initial positions if it has them, else of the reference
            realisation, which is 1; random starts scale it by 0.7–1.4). Ignored when a
            constraint fixes the size.

    Returns:
        The bound in seconds; ``0.0`` if no period is stable (the linearised continuous loop
        is not asymptotically stable on the non-neutral directions, e.g. with zero damping),
        ``inf`` if every period scanned (up to 10⁴ × the slowest time scale) is stable.
    """
    gains = Gains() if gains is None else gains
    if not isinstance(gains, Gains):
        raise TypeError(f"gains must be a baselines.Gains, got {type(gains).__name__}")
    formation, m, fr, v, factor = _resolve(
        config_or_formation, masses, friction, target_velocity, size
    )
    return _bound(formation, gains, tuple(m), tuple(fr), tuple(v), factor)


@lru_cache(maxsize=128)
def _bound(
    formation: Formation,
    gains: Gains,
    masses: tuple[float, ...],
    friction: tuple[float, ...],
    v: tuple[float, ...],
    factor: float,
) -> float:
    if factor != 1.0:  # the same scale-free shape, ``factor`` times larger
        formation = Formation(
            formation.n_agents,
            formation.dim,
            formation.constraints,
            reference_positions=formation.reference_positions * factor,
        )
    loop = _Loop(formation, gains, np.array(masses), np.array(friction), np.array(v))
    low, high = GRID_DECADES
    grid = np.logspace(-low, high, (low + high) * GRID_PER_DECADE + 1) / loop.rate
    stable = None
    for dt in grid:
        if loop.radius(float(dt)) >= 1.0:
            return 0.0 if stable is None else _bisect(loop, stable, float(dt))
        stable = float(dt)
    return float("inf")


def _bisect(loop: _Loop, stable: float, unstable: float) -> float:
    """The crossing ρ = 1 between a stable and an unstable period, by bisection in log dt.

    (Brent's method stalls here: below the crossing ρ is set by a slow mode and is flat,
    above it by a fast one, so ρ − 1 has a kink at the root.)
    """
    while unstable - stable > DT_RTOL * stable:
        mid = float(np.sqrt(stable * unstable))
        if loop.radius(mid) >= 1.0:
            unstable = mid
        else:
            stable = mid
    return stable


def warn_if_unstable(config, gains: Gains, *, stacklevel: int = 3) -> None:
    """Warn (:class:`SampledDataStabilityWarning`) when ``config.dt`` exceeds the bound.

    Formations with more than :data:`CHECK_MAX_DOF` degrees of freedom are not checked here
    (call :func:`max_stable_dt` explicitly).
    """
    if config.n_agents * config.dim > CHECK_MAX_DOF:
        return
    bound = max_stable_dt(config, gains)
    if config.dt > bound:
        warnings.warn(
            f"control period dt = {config.dt:g} s exceeds the largest stable one of the "
            f"sampled closed loop, max_stable_dt = {bound:.4g} s (baselines.stability): the "
            "baseline diverges from near the target shape; use dt < that (larger formations "
            "and stiffer constraints need shorter periods)",
            SampledDataStabilityWarning,
            stacklevel=stacklevel,
        )

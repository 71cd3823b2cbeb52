"""Sampled-data stability of the passivity baseline: the largest stable control period.

The environment holds each force over one control period dt (zero-order hold), so the
continuous-time guarantee Ḣ^cl ≤ 0 of the baseline (docs/theory.md §3) does not bound dt. This
module computes the bound of docs/theory.md §7:

1. Linearise the closed loop u = u^base(q, q̇) (:func:`baselines.reference.closed_loop_force`)
   at the target shape q* moving with v*: δu = K δq + C δq̇. K and C come from central finite
   differences of the force (one batched call for all perturbations, so every constraint
   type is covered without type-specific Jacobians; the force is affine in q̇ and a low-order
   polynomial/rational in q, so the differences are accurate to ~1e-10). Agents whose
   neighbourhoods are disjoint are perturbed in the same copy (:func:`perturbation_groups`).
2. Discretise exactly: the plant m q̈ = −D^r q̇ + u is linear and u is held over dt, so with the
   ZOH coefficients (e^{−a dt}, φ₁, φ₂) of :mod:`formation_envs.dynamics`, a = D^r/m,

       x_{k+1} = Φ(dt) x_k,   Φ = [[I, φ₁ I], [0, e^{−a dt} I]] + [[φ₂/m], [φ₁/m]] [K  C].

3. Drop the neutral directions, the ones with eigenvalue exactly 1 for every dt: position
   offsets along the motions that leave every constraint unchanged (translations, and the
   rotations/scalings of the types invariant to them; the flexes too, if the formation is not
   rigid) and uniform drifts along them that nothing damps (only when D^t and D^r vanish there).
   Velocity translations are damped by D^t, so they are *not* neutral and stay in. Φ leaves the
   neutral subspace N invariant, so the remaining eigenvalues are those of Qᵀ Φ Q with Q an
   orthonormal basis of N^⊥. Large formations (more than :data:`DENSE_MAX` of them) get the
   largest-modulus ones from ARPACK on the sparse map x ↦ (I − N Nᵀ) Φ x instead.
4. Search: ρ(dt) = spectral radius of Qᵀ Φ(dt) Q is not monotone in dt in general, so scan a
   log grid upwards from far below the fastest continuous-time mode, stop at the first grid
   point with ρ ≥ 1 and bisect (in log dt) between it and the previous, stable, point. The
   result is the first crossing: a larger stable window, if any, is ignored.

:func:`max_stable_dt` solves a few dozen eigenvalue problems of size 2dN; :func:`spectral_radius`
(the stability at one dt) one, which is what the controller's check of a large formation costs
(:func:`warn_if_unstable`).
"""

from __future__ import annotations

import warnings
from functools import lru_cache

import numpy as np
import scipy.sparse

from baselines.gains import Gains
from baselines.reference import closed_loop_force
from formation_envs.config import _per_agent
from formation_envs.constraints import members
from formation_envs.dynamics import zoh_coefficients
from formation_envs.errors import SampledDataStabilityWarning  # noqa: F401 (re-exported)
from formation_envs.formation import _INVARIANCE, RANK_RTOL, Formation

Array = np.ndarray

#: Grid points per decade of the scan for the first unstable control period.
GRID_PER_DECADE = 4
#: The scan covers [10^-a, 10^b] / (a bound on the fastest continuous-time rate).
GRID_DECADES = (3, 4)
#: :class:`~baselines.passivity.PassivityController` checks its env's dt against the bound up to
#: this many degrees of freedom dN (dense eigenvalue problems of size 2dN); above, it checks
#: the spectral radius at that dt alone (:func:`warn_if_unstable`).
CHECK_MAX_DOF = 200
#: Above this many non-neutral directions (2dN − t) the spectral radius comes from ARPACK on
#: the sparse sampled-data map rather than a dense eigenvalue problem (same to ~ARPACK_TOL).
DENSE_MAX = 2 * CHECK_MAX_DOF
#: ARPACK: eigenvalues sought (a dozen: symmetric shapes repeat them), Krylov basis size,
#: relative tolerance and restarts of the spectral radius of large formations.
ARPACK_K, ARPACK_NCV, ARPACK_TOL, ARPACK_MAXITER = 12, 80, 1e-8, 500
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
    batched call. u_i depends only on the agents sharing a constraint with i (its closed
    neighbourhood 𝒩[i]), so the agents of one :func:`perturbation_groups` colour, whose
    neighbourhoods are disjoint, are perturbed together: 4d · (colours) copies of the formation
    instead of 4dN, and the same numbers bit for bit as one agent at a time.
    """
    n, d = formation.n_agents, formation.dim
    dof = n * d
    ref = formation.reference_positions
    scale = float(np.mean(np.linalg.norm(np.diff(ref[formation.sensing_pairs], axis=1), axis=-1)))
    h = FD_STEP * max(scale, 1e-300)
    colour, near = perturbation_groups(formation)
    k = int(colour.max(initial=-1)) + 1
    step = np.zeros((k, d, n, d))  # copy (g, c) moves coordinate c of every agent of colour g
    agents, coords = np.meshgrid(np.arange(n), np.arange(d), indexing="ij")
    step[colour[agents], coords, agents, coords] = h
    step = step.reshape(k * d, n, d)
    zero = np.zeros_like(step)
    q = ref + np.concatenate([step, -step, zero, zero])
    qdot = target_velocity + np.concatenate([zero, zero, step, -step])
    u = closed_loop_force(formation, q, qdot, target_velocity, friction, gains)
    u = u.reshape(4, k * d, dof)
    copy_of = (colour[:, None] * d + np.arange(d)).reshape(-1)  # column (a, c) -> its copy
    inside = np.kron(near, np.ones((d, d), dtype=bool))  # [column, row]: row's agent ∈ 𝒩[a]
    stiffness = np.where(inside, (u[0] - u[1])[copy_of], 0.0).T / (2 * h)  # column: ∂u/∂q_k
    damping = np.where(inside, (u[2] - u[3])[copy_of], 0.0).T / (2 * h)
    return stiffness, damping


def perturbation_groups(formation: Formation) -> tuple[Array, Array]:
    """A colour per agent (N,) such that agents of one colour have disjoint closed
    neighbourhoods 𝒩[a] = {a} ∪ {agents sharing a constraint with a} (a greedy colouring of
    the graph's square), and the neighbourhoods as an (N, N) bool matrix ``near[a, i]``."""
    n = formation.n_agents
    near = np.eye(n, dtype=bool)
    for c in formation.constraints:
        m = list(members(c))
        near[np.ix_(m, m)] = True
    adjacency = scipy.sparse.csr_array(near.astype(np.float64))
    clash = (adjacency @ adjacency).tocsr()  # nonzero where 𝒩[a] ∩ 𝒩[b] ≠ ∅
    colour = np.full(n, -1, dtype=np.intp)
    for a in range(n):  # once per controller; each agent's clashes are few on sparse graphs
        used = colour[clash.indices[clash.indptr[a] : clash.indptr[a + 1]]]
        taken = np.zeros(used.size + 1, dtype=bool)
        taken[used[(used >= 0) & (used <= used.size)]] = True
        colour[a] = int(np.argmin(taken))
    return colour, near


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
    """Φ(dt) restricted to the complement of the neutral subspace, for repeated evaluation.

    Up to :data:`DENSE_MAX` non-neutral directions, ρ is the largest modulus among all the
    eigenvalues of Qᵀ Φ Q (Q: an orthonormal basis of N^⊥); above, ARPACK's few
    largest-modulus eigenvalues of the sparse map x ↦ P Φ x (P = I − N Nᵀ, which has the
    eigenvalues of Qᵀ Φ Q and zeros on N), falling back to the dense problem if ARPACK does
    not converge.
    """

    def __init__(
        self, formation: Formation, gains: Gains, masses: Array, friction: Array, v: Array
    ):
        d = formation.dim
        self.masses, self.friction = masses, friction
        stiffness, damping = linearise(formation, gains, masses, friction, v)
        self.gain = np.concatenate([stiffness, damping], axis=1)  # δu = [K C] x
        self.neutral = neutral = neutral_subspace(formation, stiffness, damping, friction)
        dof2 = 2 * stiffness.shape[0]
        self.sparse = dof2 - neutral.shape[1] > DENSE_MAX
        self._q: Array | None = None
        if self.sparse:
            self.gain = scipy.sparse.csr_array(self.gain)  # K, C: neighbours only; kept sparse
        else:
            self._q = self._basis()
        self.d = d
        # a bound on the fastest continuous-time rate (∞-norm of [[0, I], [K/m, (C − D^r)/m]]),
        # which sets where the scan starts
        minv = 1.0 / np.repeat(masses, d)
        drift = damping - np.diag(np.repeat(friction, d))
        rows = np.abs(stiffness).sum(axis=1) + np.abs(drift).sum(axis=1)
        self.rate = float(np.max(minv * rows, initial=0.0)) or 1.0

    def _basis(self) -> Array:
        """Q, an orthonormal basis (2dN, 2dN − t) of the complement of the neutral subspace."""
        neutral, dof2 = self.neutral, self.neutral.shape[0]
        if not neutral.shape[1]:
            return np.eye(dof2)
        return np.linalg.qr(neutral, mode="complete")[0][:, neutral.shape[1] :]

    def _coefficients(self, dt: float) -> tuple[Array, Array, Array, Array]:
        """Per coordinate: e^{−a dt}, φ₁, φ₂/m and φ₁/m."""
        decay, phi1, phi2 = (
            np.repeat(c, self.d)
            for c in zoh_coefficients(friction=self.friction, masses=self.masses, dt=dt)
        )
        minv = 1.0 / np.repeat(self.masses, self.d)
        return decay, phi1, phi2 * minv, phi1 * minv

    def radius(self, dt: float) -> float:
        """Spectral radius of Φ(dt) on the non-neutral directions."""
        rho = self._sparse_radius(dt) if self.sparse else None
        return self._dense_radius(dt) if rho is None else rho

    def _dense_radius(self, dt: float) -> float:
        decay, phi1, to_q, to_v = self._coefficients(dt)
        dof = decay.shape[0]
        phi = np.zeros((2 * dof, 2 * dof))
        phi[np.arange(dof), np.arange(dof)] = 1.0
        phi[np.arange(dof), dof + np.arange(dof)] = phi1
        phi[dof + np.arange(dof), dof + np.arange(dof)] = decay
        gain = self.gain.toarray() if self.sparse else self.gain  # sparse: ARPACK's fallback
        phi[:dof] += to_q[:, None] * gain
        phi[dof:] += to_v[:, None] * gain
        if self._q is None:
            self._q = self._basis()
        reduced = self._q.T @ phi @ self._q
        return float(np.max(np.abs(np.linalg.eigvals(reduced)), initial=0.0))

    def _sparse_radius(self, dt: float) -> float | None:
        """ARPACK's radius, or ``None`` if it does not converge."""
        from scipy.sparse.linalg import ArpackNoConvergence, LinearOperator, eigs

        decay, phi1, to_q, to_v = self._coefficients(dt)
        diag = scipy.sparse.diags_array
        hold = scipy.sparse.block_array(
            [[diag(np.ones_like(decay)), diag(phi1)], [None, diag(decay)]]
        )
        phi = (hold + scipy.sparse.vstack([diag(to_q) @ self.gain, diag(to_v) @ self.gain])).tocsr()
        neutral = self.neutral

        def apply(x: Array) -> Array:
            y = phi @ x
            return y - neutral @ (neutral.T @ y)

        op = LinearOperator(phi.shape, matvec=apply, dtype=float)
        start = apply(np.random.default_rng(0).standard_normal(phi.shape[0]))  # reproducible
        try:
            vals = eigs(
                op, k=ARPACK_K, which="LM", ncv=ARPACK_NCV, tol=ARPACK_TOL, v0=start,
                maxiter=ARPACK_MAXITER, return_eigenvectors=False,
            )  # fmt: skip
        except ArpackNoConvergence:
            return None
        return float(np.max(np.abs(vals), initial=0.0))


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
    loop = _loop(formation, gains, masses, friction, v, factor)
    low, high = GRID_DECADES
    grid = np.logspace(-low, high, (low + high) * GRID_PER_DECADE + 1) / loop.rate
    stable = None
    for dt in grid:
        if loop.radius(float(dt)) >= 1.0:
            return 0.0 if stable is None else _bisect(loop, stable, float(dt))
        stable = float(dt)
    return float("inf")


@lru_cache(maxsize=8)
def _loop(
    formation: Formation,
    gains: Gains,
    masses: tuple[float, ...],
    friction: tuple[float, ...],
    v: tuple[float, ...],
    factor: float,
) -> _Loop:
    if factor != 1.0:  # the same scale-free shape, ``factor`` times larger
        formation = Formation(
            formation.n_agents,
            formation.dim,
            formation.constraints,
            reference_positions=formation.reference_positions * factor,
        )
    return _Loop(formation, gains, np.array(masses), np.array(friction), np.array(v))


def spectral_radius(
    config_or_formation,
    dt: float,
    gains: Gains | None = None,
    masses: Array | float | None = None,
    friction: Array | float | None = None,
    *,
    target_velocity: Array | None = None,
    size: float | None = None,
) -> float:
    """ρ(Φ(dt)) on the non-neutral directions: the sampled closed loop, linearised at the
    target shape, is stable at the control period ``dt`` iff it is < 1 (arguments as
    :func:`max_stable_dt`). One eigenvalue problem (sparse for large formations), where
    :func:`max_stable_dt` solves a few dozen."""
    gains = Gains() if gains is None else gains
    if not isinstance(gains, Gains):
        raise TypeError(f"gains must be a baselines.Gains, got {type(gains).__name__}")
    if isinstance(dt, bool) or not (
        isinstance(dt, int | float | np.number) and np.isfinite(dt) and dt > 0
    ):
        raise ValueError(f"dt must be a finite number > 0, got {dt!r}")
    formation, m, fr, v, factor = _resolve(
        config_or_formation, masses, friction, target_velocity, size
    )
    return _loop(formation, gains, tuple(m), tuple(fr), tuple(v), factor).radius(float(dt))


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

    Up to :data:`CHECK_MAX_DOF` degrees of freedom dN the check is dt > :func:`max_stable_dt`;
    above, it is that the sampled loop is unstable at dt itself, ρ(Φ(dt)) ≥ 1
    (:func:`spectral_radius`, one sparse eigenvalue problem instead of the bound's few dozen).
    """
    if config.n_agents * config.dim > CHECK_MAX_DOF:
        rho = spectral_radius(config, config.dt, gains)
        if rho >= 1.0:
            warnings.warn(
                f"control period dt = {config.dt:g} s is unstable for the sampled closed loop "
                f"(spectral radius {rho:.4g} ≥ 1 at the target shape; baselines.stability): "
                "the baseline diverges from near the target shape; use a shorter dt "
                "(baselines.stability.max_stable_dt gives the largest stable one; larger "
                "formations and stiffer constraints need shorter periods)",
                SampledDataStabilityWarning,
                stacklevel=stacklevel,
            )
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

"""Independent reference: the continuous closed loop of docs/theory.md §3 from the *global* state.

This path never touches observations: the force is assembled from the
:class:`~formation_envs.Formation` group kernels (errors, J q̇ and Jᵀ w), and the plant of theory §1
is integrated by scipy's ``solve_ivp`` (DOP853). The environment (zero-order hold of the local
controller) must agree with it to O(dt).

    u = D^r v* − D^t (q̇ − v*) − Σ_groups Jᵀ (k_f e + D J q̇),     m q̈ = −D^r q̇ + u.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from baselines.gains import Gains
from formation_envs.formation import Formation

Array = np.ndarray


def closed_loop_force(
    formation: Formation,
    q: Array,
    qdot: Array,
    target_velocity: Array,
    friction: Array,
    gains: Gains,
) -> Array:
    """u = u^v + u^f from global positions/velocities ``(B, N, d)`` (theory §3), ``(B, N, d)``."""
    q = np.asarray(q, dtype=float)
    qdot = np.asarray(qdot, dtype=float)
    v = np.asarray(target_velocity, dtype=float)
    u = np.asarray(friction, dtype=float)[..., None] * v - gains.D_t * (qdot - v)
    for kind, group in formation.groups.items():
        w = gains.k_f * group.error(q) + gains.damping(kind) * group.jacobian_velocity(q, qdot)
        u = u - group.jacobian_transpose(q, w, formation.n_agents)
    return u


def integrate_closed_loop(
    formation: Formation,
    q0: Array,
    times: Array,
    *,
    target_velocity: Array,
    masses: Array | float = 1.0,
    friction: Array | float = 0.0,
    gains: Gains | None = None,
    qdot0: Array | None = None,
    tol: float = 1e-10,
) -> tuple[Array, Array]:
    """Positions and velocities ``(T, N, d)`` at ``times`` of the continuous closed loop.

    DOP853 with ``rtol = atol = tol`` (default 1e-10) from q(0) = ``q0`` and q̇(0) = ``qdot0``
    (default 0).
    """
    gains = Gains() if gains is None else gains
    q0 = np.asarray(q0, dtype=float)
    n, d = q0.shape
    m = np.broadcast_to(np.asarray(masses, dtype=float), (n,))
    dr = np.broadcast_to(np.asarray(friction, dtype=float), (n,))
    v = np.asarray(target_velocity, dtype=float)
    qd0 = np.zeros_like(q0) if qdot0 is None else np.asarray(qdot0, dtype=float)

    def rhs(_t: float, x: Array) -> Array:
        q, qdot = x[: n * d].reshape(1, n, d), x[n * d :].reshape(1, n, d)
        u = closed_loop_force(formation, q, qdot, v, dr, gains)
        acc = (u - dr[:, None] * qdot) / m[:, None]
        return np.concatenate([qdot.ravel(), acc.ravel()])

    times = np.asarray(times, dtype=float)
    sol = solve_ivp(
        rhs,
        (float(times[0]), float(times[-1])),
        np.concatenate([q0.ravel(), qd0.ravel()]),
        method="DOP853",
        t_eval=times,
        rtol=tol,
        atol=tol,
    )
    if not sol.success:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    x = sol.y.T
    return x[:, : n * d].reshape(-1, n, d), x[:, n * d :].reshape(-1, n, d)

"""Optimal references: centralised, full-state controllers that minimise the env's episode cost.

The plant of docs/theory.md §1 is linear and held over dt (exact ZOH, :mod:`formation_envs.
dynamics`). In error coordinates x = (δq, ξ), δq = q − q_ref − v* t (q_ref a realisation of the
target shape), ξ = q̇ − v*, flattened agent-major, one period is

    x_{k+1} = A x_k + B u_k + c,   A = [[I, φ₁], [0, e^{−a dt}]],  B = [[φ₂/m], [φ₁/m]],

with c = ((φ₁ − dt) v*, (e^{−a dt} − 1) v*) (zero without friction). The env charges
r_k = −dt·c_k, c_k = H^cl(x_{k+1}) + w·|u_k|² (``formation_envs.engine``); with
H^cl ≈ x_{k+1}ᵀ Q x_{k+1}, Q = ½ blockdiag(∇²V(q_ref), M ⊗ I_d) (exact for displacement:
∇²V = L ⊗ I_d), the episode cost of a plan U = (u_0 … u_{T−1}) is

    J(U) = dt Σ_k [x_{k+1}ᵀ Q x_{k+1} + w |u_k|²],

a convex quadratic. :func:`solve_box_qp` minimises it exactly under the action box
lo ≤ u_k ≤ hi by a primal-dual active-set method whose linear solves are affine Riccati
recursions (the inputs at a bound are fixed, the others free), O(T) per iteration; at the end
the KKT conditions hold to round-off (:func:`kkt_residual`).

* :class:`ExactLQR` (``baselines.evaluate --policy lqr``): that optimum on the displacement
  task with an unperturbed plant, planned from each episode's start and played back. Exact:
  its played-back episode cost is the minimum over all action sequences in the box.
* :class:`LinearisedLQR` (``--policy tvlqr``): time-varying LQR gains of the linearisation at
  the target shape, applied to the state relative to the target shape re-aligned to the
  formation each step (translation; rotation and scale where the constraints are invariant to
  them), clipped to the action space. Any task and condition; *achieved, not a bound*.

Both read the true state from the engine (``engine.sim``): they are not distributed.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from baselines.rollout import config_of
from formation_envs.dynamics import zoh_coefficients

Array = np.ndarray

#: PDAS iterations before :func:`solve_box_qp` gives up (it converges in a few on the tasks).
MAX_ITERATIONS = 200


@dataclass(eq=False)
class LinearModel:
    """x_{k+1} = A x_k + B u_k + c with the stage cost dt·(x_{k+1}ᵀ Q x_{k+1} + w |u_k|²)."""

    A: Array
    B: Array
    c: Array
    Q: Array
    w: float
    dt: float
    #: :func:`free_pass` per horizon T
    passes: dict[int, tuple[Array, Array, Array, Array]] = field(default_factory=dict, repr=False)

    def rollout(self, x0: Array, U: Array) -> Array:
        """States x_1 … x_T of plan ``U`` (T, m) from ``x0``: (T, n)."""
        xs, x = np.empty((len(U), len(x0))), np.asarray(x0, dtype=float)
        for k, u in enumerate(U):
            x = self.A @ x + self.B @ u + self.c
            xs[k] = x
        return xs

    def cost(self, x0: Array, U: Array) -> float:
        """J(U) = dt Σ_k (x_{k+1}ᵀ Q x_{k+1} + w |u_k|²)."""
        xs = self.rollout(x0, U)
        return float(self.dt * (np.einsum("ki,ij,kj->", xs, self.Q, xs) + self.w * np.sum(U * U)))

    def gradient(self, x0: Array, U: Array) -> Array:
        """∂J/∂u_k (T, m), by the adjoint μ_k = 2 dt Q x_k + Aᵀ μ_{k+1}, μ_{T+1} = 0."""
        xs = self.rollout(x0, U)
        grad, mu = np.empty_like(U, dtype=float), np.zeros(len(x0))
        for k in range(len(U) - 1, -1, -1):
            mu = 2.0 * self.dt * self.Q @ xs[k] + mu  # μ_{k+1} (Aᵀ applied below)
            grad[k] = 2.0 * self.dt * self.w * U[k] + self.B.T @ mu
            mu = self.A.T @ mu
        return grad


def energy_hessian(formation, q: Array) -> Array:
    """∇²V at a configuration ``q`` (N, d) that meets every constraint (e = 0):
    Σ_groups 2·w_type·J_trueᵀ J_true, V = Σ w_type |e|² (exact there; (N·d, N·d))."""
    q = np.asarray(q, dtype=float)[None]
    n = formation.n_agents
    hess = np.zeros((q.size, q.size))
    for group in formation.groups.values():
        jac = group.true_jacobian(q, n)[0]
        hess += 2.0 * group.spec_type.energy_weight * jac.T @ jac
    return hess


def linear_model(config, hessian: Array | None = None) -> LinearModel:
    """The ZOH model of ``config``'s nominal plant (masses, friction, v*, dt, w) with the
    formation Hessian ``hessian`` (default: :func:`energy_hessian` at the reference shape)."""
    formation = config.formation
    n, d = formation.n_agents, formation.dim
    m = np.asarray(config.masses, dtype=float)
    decay, phi1, phi2 = (x[0] for x in zoh_coefficients(m[None], config.friction[None], config.dt))
    per = lambda x: np.repeat(np.asarray(x, dtype=float), d)  # noqa: E731  agent → coordinates
    eye = np.eye(n * d)
    A = np.block([[eye, np.diag(per(phi1))], [np.zeros((n * d, n * d)), np.diag(per(decay))]])
    B = np.vstack([np.diag(per(phi2 / m)), np.diag(per(phi1 / m))])
    v = np.tile(np.asarray(config.target_velocity, dtype=float), n)
    c = np.concatenate([(per(phi1) - config.dt) * v, (per(decay) - 1.0) * v])
    if hessian is None:
        hessian = energy_hessian(formation, formation.reference_positions)
    Q = 0.5 * np.block(
        [[hessian, np.zeros((n * d, n * d))], [np.zeros((n * d, n * d)), np.diag(per(m))]]
    )
    return LinearModel(A, B, c, Q, float(config.effort_weight), float(config.dt))


def _step_back(
    model: LinearModel, P: Array, p: Array, free: Array, drift: Array
) -> tuple[Array, Array, Array, Array]:
    """One step of the affine Riccati recursion: from V_{k+1}(x) = xᵀPx + 2pᵀx + const and
    x_{k+1} = A x + B_F u_F + drift, the optimal u_F = K x + k0 and V_k's (P, p)."""
    A, dt, w = model.A, model.dt, model.w
    Bf = model.B[:, free]
    S = dt * model.Q + P
    R = dt * w * np.eye(Bf.shape[1]) + Bf.T @ S @ Bf
    K = -np.linalg.solve(R, Bf.T @ S @ A)
    k0 = -np.linalg.solve(R, Bf.T @ (S @ drift + p))
    Acl = A + Bf @ K
    P_new = Acl.T @ S @ Acl + dt * w * K.T @ K
    p_new = Acl.T @ (S @ (Bf @ k0 + drift) + p) + dt * w * K.T @ k0
    return K, k0, 0.5 * (P_new + P_new.T), p_new


def free_pass(model: LinearModel, T: int) -> tuple[Array, Array, Array, Array]:
    """The backward pass with every input free (independent of x_0; cached on ``model``):
    K_k (T, m, n), k0_k (T, m) and V_k's P_k (T + 1, n, n), p_k (T + 1, n), V_T = 0."""
    if T not in model.passes:
        n, m = model.B.shape
        K, k0 = np.empty((T, m, n)), np.empty((T, m))
        P, p = np.zeros((T + 1, n, n)), np.zeros((T + 1, n))
        free = np.ones(m, dtype=bool)
        for k in range(T - 1, -1, -1):
            K[k], k0[k], P[k], p[k] = _step_back(model, P[k + 1], p[k + 1], free, model.c)
        model.passes[T] = (K, k0, P, p)
    return model.passes[T]


def riccati_plan(
    model: LinearModel, x0: Array, T: int, fixed: Array | None = None, values: Array | None = None
) -> Array:
    """The plan (T, m) minimising J with inputs ``fixed`` (T, m bool) held at ``values``
    (affine time-varying Riccati recursion over the free inputs; all free by default). After
    the last step with a fixed input the recursion is :func:`free_pass`'s."""
    K_free, k0_free, P_free, p_free = free_pass(model, T)
    m = model.B.shape[1]
    fixed = np.zeros((T, m), dtype=bool) if fixed is None else np.asarray(fixed, dtype=bool)
    values = np.zeros((T, m)) if values is None else np.asarray(values, dtype=float)
    rows = np.flatnonzero(fixed.any(axis=1))
    last = int(rows[-1]) + 1 if rows.size else 0
    P, p = P_free[last], p_free[last]
    head: list[tuple[Array, Array, Array]] = [None] * last  # type: ignore[list-item]
    for k in range(last - 1, -1, -1):
        free = ~fixed[k]
        drift = model.c + model.B[:, ~free] @ values[k, ~free]  # fixed inputs: a known drift
        K, k0, P, p = _step_back(model, P, p, free, drift)
        head[k] = (free, K, k0)
    U, x = np.where(fixed, values, 0.0), np.asarray(x0, dtype=float)
    for k in range(T):
        if k < last:
            free, K, k0 = head[k]
            U[k, free] = K @ x + k0
        else:
            U[k] = K_free[k] @ x + k0_free[k]
        x = model.A @ x + model.B @ U[k] + model.c
    return U


def kkt_residual(model: LinearModel, x0: Array, U: Array, lo: Array, hi: Array) -> float:
    """Largest violation of the box QP's KKT conditions at ``U`` (free inputs ∂J/∂u = 0,
    inputs at hi ∂J/∂u ≤ 0, at lo ≥ 0), relative to the problem's scale max |∂J/∂u| at U = 0,
    or of the box itself (absolute)."""
    g = model.gradient(x0, U)
    scale = max(float(np.max(np.abs(model.gradient(x0, np.zeros_like(U))))), 1e-300)
    at_hi, at_lo = U >= hi, U <= lo
    free = ~(at_hi | at_lo)
    viol = [
        np.abs(g[free]).max(initial=0.0),
        np.maximum(g[at_hi], 0.0).max(initial=0.0),
        np.maximum(-g[at_lo], 0.0).max(initial=0.0),
    ]
    outside = max(float(np.max(U - hi)), float(np.max(lo - U)), 0.0)
    return max(max(viol) / scale, outside)


def solve_box_qp(
    model: LinearModel, x0: Array, T: int, lo: float | Array, hi: float | Array
) -> tuple[Array, int]:
    """The exact minimiser of J(U) over lo ≤ u_k ≤ hi (componentwise), and the number of
    active-set iterations (0: the unconstrained optimum is inside the box).

    Primal-dual active set (Hintermüller, Ito & Kunisch, SIAM J. Optim. 13, 2002): with the
    gradient g = ∂J/∂U, the inputs with U − g > hi (resp. < lo) are fixed at the bound, the
    rest solved by :func:`riccati_plan`; stop when the sets repeat (then KKT holds).
    """
    m = model.B.shape[1]
    lo = np.broadcast_to(np.asarray(lo, dtype=float), (T, m))
    hi = np.broadcast_to(np.asarray(hi, dtype=float), (T, m))
    U = riccati_plan(model, x0, T)
    if np.all((U >= lo) & (U <= hi)):
        return U, 0
    g = np.zeros_like(U)
    sets = None
    for it in range(1, MAX_ITERATIONS + 1):
        trial = U - g
        upper, lower = trial > hi, trial < lo
        if sets is not None and np.array_equal(upper, sets[0]) and np.array_equal(lower, sets[1]):
            return U, it - 1
        sets = (upper, lower)
        U = riccati_plan(model, x0, T, upper | lower, np.where(upper, hi, lo))
        g = model.gradient(x0, U)
        g[~(upper | lower)] = 0.0  # zero up to round-off: the Riccati solve's optimality
    raise RuntimeError(f"the box QP's active set did not settle in {MAX_ITERATIONS} iterations")


def _frame(config) -> tuple[Array, Array]:
    """The reference realisation q_ref (N, d) and v* (d,)."""
    return (
        np.asarray(config.formation.reference_positions, dtype=float),
        np.asarray(config.target_velocity, dtype=float),
    )


def check_exact(config) -> None:
    """ValueError unless :class:`ExactLQR` is exact for ``config``: the displacement task
    (quadratic V) with an unperturbed plant (no conditions) and unnormalised actions."""
    if set(config.formation.groups) != {"displacement"}:
        raise ValueError(
            "the exact LQR needs a displacement formation (quadratic energy); got the "
            f"constraint types {sorted(config.formation.groups)}: use --policy tvlqr"
        )
    if not config.conditions.is_nominal:
        raise ValueError(
            "the exact LQR needs the unperturbed plant (conditions 'nominal'): its plan is "
            "open loop; use --policy tvlqr"
        )
    if config.normalize_actions:
        raise ValueError(
            "the exact LQR drives forces in newtons: build the env without normalize_actions"
        )


class _FullState(ABC):
    """A centralised policy reading the engine's true state: a
    :class:`~baselines.rollout.BatchPolicy` (``bind(engine)``, ``obs (B, N, size) → forces``),
    also callable with a PettingZoo env's observation dict (it then reads that env's engine)."""

    def __init__(self, env) -> None:
        self.config = config_of(env)
        self.engine = None
        self._own_engine = getattr(getattr(env, "unwrapped", env), "engine", None)

    def bind(self, engine) -> None:
        self.engine = engine

    @abstractmethod
    def forces(self, obs: Array) -> Array:
        """Forces ``(B, N, d)`` of the bound engine's copies (the observations are not read)."""

    def __call__(self, obs):
        if isinstance(obs, dict):  # a PettingZoo env's step: its own engine, copy 0
            if self._own_engine is None:
                raise ValueError(
                    f"{type(self).__name__} was built from a config: it takes batched "
                    "observations through baselines.rollout, not an observation dict"
                )
            if self.engine is not self._own_engine or int(self._own_engine.steps[0]) == 0:
                self.bind(self._own_engine)
                self.reset(np.array([0]))
            u = self.forces(np.zeros((1, self.config.n_agents, 0)))[0]
            return {a: u[int(a.rsplit("_", 1)[1])].astype(np.float32) for a in obs}
        if self.engine is None:
            raise RuntimeError(f"{type(self).__name__}.bind(engine) must come before a step")
        return self.forces(obs)

    def reset(self, indices: Array) -> None:  # noqa: B027 (a hook; most references keep no state)
        """Copies ``indices`` start an episode (nothing to clear by default)."""


class ExactLQR(_FullState):
    """The exact minimum-cost plan of each episode (module docstring), played back.

    At each episode start it solves the box QP from the engine's true state over the episode's
    remaining steps and returns its inputs in turn.
    """

    def __init__(self, env) -> None:
        super().__init__(env)
        check_exact(self.config)
        self.model = linear_model(self.config)
        self.bound = float(np.float32(self.config.max_force))
        cfg = self.config
        #: each copy's plan (B, T, N, d), zero past its end, and the engine step it starts at
        self.plans = np.zeros((0, cfg.max_steps, cfg.n_agents, cfg.dim))
        self.start = np.zeros(0, dtype=np.int64)

    def initial_state(self, q: Array, qdot: Array, t: float) -> Array:
        """x = (q − q_ref − v* t, q̇ − v*), flattened: one copy's ``q``, ``qdot`` (N, d)."""
        q_ref, v = _frame(self.config)
        return np.concatenate([(q - q_ref - v * t).ravel(), (qdot - v).ravel()])

    def plan(self, q: Array, qdot: Array, steps_done: int = 0) -> Array:
        """The optimal forces (T − steps_done, N, d) from the state (q, q̇) after ``steps_done``."""
        cfg = self.config
        x0 = self.initial_state(q, qdot, steps_done * cfg.dt)
        T = cfg.max_steps - steps_done
        U, _ = solve_box_qp(self.model, x0, T, -self.bound, self.bound)
        return U.reshape(T, cfg.n_agents, cfg.dim)

    def reset(self, indices: Array) -> None:
        if self.engine is None:
            raise RuntimeError("ExactLQR.bind(engine) must be called before reset")
        sim, steps, b = self.engine.sim, self.engine.steps, self.engine.num_envs
        if len(self.plans) != b:
            self.plans = np.zeros((b, *self.plans.shape[1:]))
            self.start = np.zeros(b, dtype=np.int64)
        for c in np.asarray(indices).tolist():  # one QP per starting episode
            plan = self.plan(sim.q[c], sim.qdot[c], int(steps[c]))
            self.plans[c] = 0.0
            self.plans[c, : len(plan)] = plan
            self.start[c] = int(steps[c])

    def forces(self, obs: Array) -> Array:
        k = np.asarray(self.engine.steps) - self.start
        k = np.clip(k, 0, self.plans.shape[1] - 1)  # a finished copy's force is unused
        return self.plans[np.arange(len(k)), k][: len(obs)]


def _align(q: Array, ref: Array, alive: Array, rotate: bool, scale: bool) -> tuple[Array, Array]:
    """The target shape ``ref`` (N, d) moved onto the live agents of ``q`` (B, N, d) by a
    translation, and a rotation and a scaling where allowed (least squares over the agents
    with ``alive`` (B, N), Kabsch): (aligned (B, N, d), R (B, d, d))."""
    b, _, d = q.shape
    wts = alive / np.maximum(alive.sum(axis=1, keepdims=True), 1)  # (B, N), rows sum to 1
    q_mean = np.einsum("bn,bnd->bd", wts, q)[:, None]
    r_mean = np.einsum("bn,nd->bd", wts, ref)[:, None]
    qc, pc = q - q_mean, ref[None] - r_mean
    R = np.broadcast_to(np.eye(d), (b, d, d)).copy()
    if rotate:
        u, _, vt = np.linalg.svd(np.einsum("bn,bnd,bne->bde", wts, pc, qc))
        sign = np.sign(np.linalg.det(np.einsum("bij,bjk->bik", u, vt)))
        u[..., -1] *= sign[:, None]
        R = np.einsum("bij,bjk->bki", u, vt)  # R p ≈ q
    rp = np.einsum("bij,bnj->bni", R, pc)
    if scale:
        s = np.einsum("bn,bni,bni->b", wts, rp, qc) / np.einsum("bn,bni,bni->b", wts, pc, pc)
        rp = np.maximum(s, 1e-6)[:, None, None] * rp
    return q_mean + rp, R


class LinearisedLQR(_FullState):
    """Time-varying LQR on the linearisation at the target shape, re-aligned each step
    (module docstring): u_k = R K_k Rᵀ (q − q_aligned, q̇ − v*), clipped to the action space.
    A failed agent (``engine.alive``) is left out of the alignment and its state counts as on
    target.

    Gains K_k of the finite-horizon problem over the episode (no box: an approximation, as the
    linearisation is), indexed by the engine's step. Achieved, not a bound.
    """

    def __init__(self, env) -> None:
        super().__init__(env)
        cfg = self.config
        if cfg.normalize_actions:
            raise ValueError(
                "LinearisedLQR drives forces in newtons: build the env without normalize_actions"
            )
        model = linear_model(cfg)
        self.gains = free_pass(model, cfg.max_steps)[0]  # K_k (T, m, n)
        self.bound = float(np.float32(cfg.action_bound))
        self.ref, self.v = _frame(cfg)
        f = cfg.formation
        self.rotate, self.scale = bool(f.rotation_invariant), bool(f.scaling_invariant)

    def forces(self, obs: Array) -> Array:
        sim, alive = self.engine.sim, self.engine.alive
        q, qdot = np.asarray(sim.q, dtype=float), np.asarray(sim.qdot, dtype=float)
        aligned, R = _align(q, self.ref, alive, self.rotate, self.scale)
        # Rᵀ(q − q_aligned), Rᵀξ; a failed agent counts as on target (its force is lost)
        dq = np.einsum("bji,bnj->bni", R, q - aligned) * alive[..., None]
        xi = np.einsum("bji,bnj->bni", R, qdot - self.v) * alive[..., None]
        x = np.concatenate([dq.reshape(len(q), -1), xi.reshape(len(q), -1)], axis=1)
        k = np.minimum(np.asarray(self.engine.steps), len(self.gains) - 1)
        u = np.einsum("bij,bj->bi", self.gains[k], x).reshape(q.shape)
        u = np.einsum("bij,bnj->bni", R, u)
        return np.clip(u, -self.bound, self.bound)[: len(obs)]

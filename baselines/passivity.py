"""The paper's passivity-based controllers (SPEC §3), acting from local observations only.

For agent i the force is u_i = u^v_i + u^f_i with

* velocity tracking (internal feedback, eq. (uv) with the sign erratum fixed):
  u^v_i = + D^r_i v* − D^t ξ_i, ξ_i = q̇_i − v*;
* formation (external feedback): u^f = − Σ_groups Jᵀ (e + D J q̇), i.e. per constraint slot of
  agent i, in its own frame (r = q_j − q_i, w = q̇_j − q̇_i, see ``formation_envs.observation``):

  =============  ========================================================  =========
  type           force on agent i                                          paper eq.
  =============  ========================================================  =========
  displacement   (r − r*) + D^f w                                          (uc)
  distance       r (|r|² − d*² + D^d rᵀw)                                  (cld)
  bearing        P_r/|r| (unit(r) − s* + D^b P_r w/|r|)                    (clb)
  angle, vertex  (g_b + g_c)(e + d^a ė)                                    (cla)
  angle, other   −g_i (e + d^a ė)                                          (cla)
  =============  ========================================================  =========

  with ė = R^a q̇ and g the angle Jacobian blocks of SPEC §2. The printed (cla) lacks the
  minus sign; this is −∇ of the energy ½e², so H^cl is non-increasing.

Only the agent's own observation vector enters its force, so the controller is distributed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from formation_envs.constraints import KINDS
from formation_envs.observation import ObservationLayout

Array = np.ndarray
_TINY = 1e-12


@dataclass(frozen=True)
class Gains:
    """Controller gains; the defaults are the paper's Section 5 values (SPEC §4).

    D_t: velocity damping D^t (scalar × I). D_f: displacement damping D^f_j. D_d: distance
    damping D^d_j. D_b: bearing damping D^b_j (scalar × I). d_a: angle damping d^a_l.
    """

    D_t: float = 1.0
    D_f: float = 1.0
    D_d: float = 1.0
    D_b: float = 1.0
    d_a: float = 3.0

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"gain {name} must be finite and ≥ 0, got {value!r}")


def _dot(a: Array, b: Array) -> Array:
    return np.sum(a * b, axis=-1, keepdims=True)


def _unit_and_norm(x: Array) -> tuple[Array, Array]:
    r = np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), _TINY)
    return x / r, r


def _project(s: Array, x: Array) -> Array:
    return x - s * _dot(s, x)


def formation_force(layout: ObservationLayout, obs: Array, gains: Gains) -> Array:
    """u^f from observations ``(..., size)``: the sum over the agent's constraint slots."""
    f = layout.unpack(obs)
    mask, kind = f["mask"], np.argmax(f["kind"], axis=-1)[..., None]
    target, err = f["target"], f["error"]
    r1, w1, r2, w2 = f["r1"], f["w1"], f["r2"], f["w2"]
    s1, n1 = _unit_and_norm(r1)

    disp = err + gains.D_f * w1
    dist = r1 * (err[..., :1] + gains.D_d * _dot(r1, w1))
    bear = _project(s1, err + gains.D_b * _project(s1, w1) / n1) / n1

    # angle: u = vector from the vertex to this agent's "self" member, v = to the third member
    vertex = f["is_vertex"] > 0.5
    u_vec = np.where(vertex, r1, -r1)
    v_vec = np.where(vertex, r2, r2 - r1)
    du = np.where(vertex, w1, -w1)  # velocity of the u-end relative to the vertex
    dv = np.where(vertex, w2, w2 - w1)
    su, nu = _unit_and_norm(u_vec)
    sv, nv = _unit_and_norm(v_vec)
    gu = _project(su, sv) / nu
    gv = _project(sv, su) / nv
    edot = _dot(gu, du) + _dot(gv, dv)
    tau = err[..., :1] + gains.d_a * edot
    ang = np.where(vertex, (gu + gv) * tau, -gu * tau)

    forces = np.select(
        [kind == KINDS.index(k) for k in ("displacement", "distance", "bearing", "angle")],
        [disp, dist, bear, ang],
    )
    return np.sum(forces * mask, axis=-2)


def velocity_force(layout: ObservationLayout, obs: Array, gains: Gains, friction: Array,
                   target_velocity: Array) -> Array:
    """u^v = D^r v* − D^t ξ (eq. (uv), sign erratum fixed); ``friction`` broadcast per agent."""
    xi = np.asarray(obs)[..., layout.velocity_error]
    return np.asarray(friction)[..., None] * target_velocity - gains.D_t * xi


class PassivityController:
    """The paper's controller for an environment: ``actions = controller(observations)``.

    Built with one call, ``PassivityController(env)``; works with any task module's
    ``parallel_env`` (or a wrapper around one). Agent i's force uses only ``observations[i]``.

    Args:
        env: the PettingZoo Parallel env (its nominal friction D^r, v* and layout are read once).
        gains: :class:`Gains` (paper values by default).
        saturate: bound each force component to the env's action space (documented saturation,
            off by default; the paper's law is unbounded).
    """

    def __init__(self, env, gains: Gains | None = None, *, saturate: bool = False) -> None:
        base = getattr(env, "unwrapped", env)
        cfg = base.config
        self.layout: ObservationLayout = base.layout
        self.gains = gains or Gains()
        self.friction = np.asarray(cfg.friction, dtype=float)  # nominal D^r_i (N,)
        self.target_velocity = np.asarray(cfg.target_velocity, dtype=float)
        self.max_force = cfg.max_force if saturate else None
        self.agents = list(base.possible_agents)

    def batch(self, obs: Array, friction: Array | None = None) -> Array:
        """Forces for observations shaped ``(..., N, size)`` (any leading batch axes)."""
        obs = np.asarray(obs, dtype=float)
        fr = self.friction if friction is None else friction
        u = velocity_force(self.layout, obs, self.gains, fr, self.target_velocity)
        u = u + formation_force(self.layout, obs, self.gains)
        if self.max_force is not None:
            u = np.clip(u, -self.max_force, self.max_force)
        return u

    def __call__(self, observations: dict[str, Array]) -> dict[str, Array]:
        names = list(observations)
        index = [self.agents.index(a) for a in names]
        obs = np.stack([observations[a] for a in names])
        u = self.batch(obs, self.friction[index])
        return {a: u[k].astype(np.float32) for k, a in enumerate(names)}

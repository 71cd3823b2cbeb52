"""The paper's passivity-based controllers (docs/theory.md §3), acting from local observations only.

For agent i the force is u_i = u^v_i + u^f_i (eq. (uc)) with

* velocity tracking (internal feedback, eq. (uv) with the sign erratum fixed, docs/theory.md §3):
  u^v_i = + D^r_i v* − D^t ξ_i, ξ_i = q̇_i − v*;
* formation (external feedback): u^f = − Σ_groups Jᵀ (e + D J q̇), i.e. per constraint slot of
  agent i, in its own frame (r = q_j − q_i, w = q̇_j − q̇_i, see ``formation_envs.observation``),
  each slot's term by its type's compiled ``force_kernel``, beside its error in
  ``formation_envs/constraints/<type>.py`` (displacement (r − r*) + D^f w, eqs. (uy), (uc);
  distance r (e + D^d rᵀw), (cld); bearing P_r/|r| (e + D^b P_r w/|r|), (clb); angle
  ∓g (e + d^a ė), (cla), whose printed form lacks the minus sign of −∇ ½e²; …). A mix of types
  (eq. (clh), heterogeneous) is the sum of the per-type terms, so H^cl is non-increasing.

Only the agent's own observation vector enters its force, so the controller is distributed.
All functions are batched over any leading axes: observations ``(..., N, size)``.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import numpy as np

from baselines import passivity_numba
from baselines.barrier import Barrier, serve_first
from baselines.gains import DAMPING_GAIN, Gains
from baselines.stability import max_stable_dt, warn_if_unstable
from formation_envs.observation import ObservationLayout

__all__ = ["DAMPING_GAIN", "Gains", "PassivityController", "formation_force"]

Array = np.ndarray
_sum = np.add.reduce  # np.sum without its Python-level dispatch (the same reduction)


def formation_force(layout: ObservationLayout, obs: Array, gains: Gains) -> Array:
    """u^f_i from observations ``(..., size)`` → ``(..., d)``, in float64: the sum over i's
    constraint slots, each by its type's compiled ``force_kernel`` (damping from
    :meth:`Gains.damping`; the formation gain k_f scales every slot's error)."""
    obs = np.asarray(obs, dtype=float)
    if gains.k_f != 1.0:  # k_f·e in every slot: the terms are linear in e, so k_f·(−Jᵀe)
        obs = obs.copy()
        slots = obs[..., layout.slots].reshape(*obs.shape[:-1], layout.max_degree, -1)
        slots[..., layout.slot_offsets["error"]] *= gains.k_f
        obs[..., layout.slots] = slots.reshape(*obs.shape[:-1], -1)
    return passivity_numba.formation_force(obs, layout.dim, *_tables(layout, gains))


@functools.lru_cache(maxsize=32)
def _tables(layout: ObservationLayout, gains: Gains) -> tuple[Array, ...]:
    """The compiled law's tables of ``layout`` and ``gains`` (:func:`passivity_numba.tables`)."""
    return passivity_numba.tables(layout, gains.damping)


def velocity_force(
    layout: ObservationLayout,
    obs: Array,
    gains: Gains,
    friction: Array,
    target_velocity: Array,
    *,
    printed_sign: bool = False,
) -> Array:
    """u^v_i = D^r_i v* − D^t ξ_i (eq. (uv), sign erratum fixed), ``(..., N, d)``.

    ``friction`` is the nominal D^r_i broadcast per agent (``(N,)`` or ``(..., N)``).
    ``printed_sign=True`` uses the paper's printed −D^r_i v* instead: with D^r ≠ 0 it leaves a
    steady velocity error ξ = −2 D^r v*/(D^r + D^t) (kept only to demonstrate the erratum).
    """
    xi = np.asarray(obs)[..., layout.velocity_error]
    sign = -1.0 if printed_sign else 1.0
    return sign * np.asarray(friction)[..., None] * target_velocity - gains.D_t * xi


class PassivityController:
    """The paper's controller for an environment: ``actions = controller(observations)``.

    u_i = u^v_i + u^f_i (eq. (uc)): velocity tracking (uv) plus the formation feedback of every
    constraint type the formation uses ((uy)/(uc), (cld), (clb), (cla), their sum (clh)). Built
    with one call, ``PassivityController(env)``, or from the plant description alone,
    ``PassivityController.from_config(config)`` (an :class:`~formation_envs.config.EnvConfig`);
    works with any task module's ``parallel_env`` (or a wrapper around one). Agent i's force
    uses only ``observations[i]``.

    Actions are valid by default: each force component is clipped to the agent's action space
    (±``max_force``, the actuator limit under ``conditions="saturated"``/``"hard"``), so the
    env never rejects them. The paper's law is unbounded; ``clip=False`` returns it unclipped
    (an env raises on a force outside its action space, so use it where forces stay inside,
    or off-env, e.g. against :mod:`baselines.reference`). Clipping keeps the sign of every
    component; it leaves forces inside the space bit for bit unchanged.

    Args:
        env: the PettingZoo Parallel env (its nominal friction D^r, v*, layout and action
            spaces are read once).
        gains: :class:`Gains` (paper values by default).
        clip: clip each force component to the agent's action space (default True).
        saturate: the former name of ``clip`` (overrides it when given).
        printed_sign: use the paper's printed −D^r v* in eq. (uv) (wrong; for the erratum demo).
        barrier: add the collision barrier of docs/theory.md §11 (``True``: the default
            :class:`~baselines.barrier.Barrier`, or a ``Barrier``), sensed through the env's
            neighbour slots (``neighbours=k``). The barrier's force is served first: it is
            scaled to fit the action space and the actuator limit, and the paper's law gets
            what is left (so with a barrier every force is inside the space, ``clip`` or not).
    """

    def __init__(
        self,
        env,
        gains: Gains | None = None,
        *,
        clip: bool = True,
        saturate: bool | None = None,
        printed_sign: bool = False,
        barrier: Barrier | bool | None = None,
    ) -> None:
        base = getattr(env, "unwrapped", env)
        # vector envs (formation_envs.vector) name the per-agent space agent_action_space
        space_of = getattr(base, "agent_action_space", None) or base.action_space
        spaces = [space_of(a) for a in base.possible_agents]
        bounds = (
            np.stack([np.asarray(s.low, dtype=float) for s in spaces]),
            np.stack([np.asarray(s.high, dtype=float) for s in spaces]),
        )
        self._setup(
            base.config,
            base.layout,
            list(base.possible_agents),
            bounds,
            gains,
            clip if saturate is None else saturate,
            printed_sign,
            barrier,
        )

    @classmethod
    def from_config(
        cls,
        config,
        gains: Gains | None = None,
        *,
        clip: bool = True,
        printed_sign: bool = False,
        barrier: Barrier | bool | None = None,
    ) -> PassivityController:
        """The controller of the plant ``config`` (an :class:`~formation_envs.config.EnvConfig`):
        agents ``agent_0 …``, the observation layout of ``config.formation`` and the action
        space ±``config.max_force`` of every env form built from it."""
        from formation_envs.config import EnvConfig

        if not isinstance(config, EnvConfig):
            raise ValueError(
                f"config must be a formation_envs.config.EnvConfig, got {type(config).__name__}"
            )
        self = cls.__new__(cls)
        n, d = config.n_agents, config.dim
        bound = np.full((n, d), float(np.float32(config.max_force)))
        self._setup(
            config,
            config.layout,
            [f"agent_{i}" for i in range(n)],
            (-bound, bound),
            gains,
            clip,
            printed_sign,
            barrier,
        )
        return self

    def _setup(self, cfg, layout, agents, bounds, gains, clip, printed_sign, barrier) -> None:
        self.layout: ObservationLayout = layout
        self.gains = Gains() if gains is None else gains
        if not isinstance(self.gains, Gains):
            raise ValueError(f"gains must be a baselines.Gains, got {type(gains).__name__}")
        if not isinstance(clip, bool | np.bool_):
            raise ValueError(f"clip must be True or False, got {clip!r}")
        self.friction = np.asarray(cfg.friction, dtype=float)  # nominal D^r_i (N,)
        self.target_velocity = np.asarray(cfg.target_velocity, dtype=float)
        self.printed_sign = bool(printed_sign)
        sign = -1.0 if self.printed_sign else 1.0
        #: (±)D^r_i v* per agent (N, d), the first term of eq. (uv), as velocity_force has it
        self._nominal_drive = sign * self.friction[..., None] * self.target_velocity
        self._tables: tuple[Array, ...] | None = None  # the numba kernel's, on first use
        self.agents = agents
        self._index = {a: k for k, a in enumerate(self.agents)}
        self.clip = bool(clip)
        #: (low, high) per agent (N, d): the action spaces (clipped to when ``clip``)
        self.action_bounds: tuple[Array, Array] = bounds
        self.bounds: tuple[Array, Array] | None = bounds if self.clip else None

        self._config = cfg
        #: 1/max_force when the env takes normalised actions a = u / max_force, else None
        self.action_scale: float | None = (
            1.0 / float(cfg.max_force) if getattr(cfg, "normalize_actions", False) else None
        )
        self.barrier: Barrier | None = _resolve_barrier(barrier, cfg, layout)
        cond = getattr(cfg, "conditions", None)
        #: the actuator limit L and its kind the barrier is served first from (None: no limit)
        self._limit = (
            getattr(cond, "force_limit", None),
            getattr(cond, "force_limit_kind", "norm"),
        )
        warn_if_unstable(cfg, self.gains)

    def max_stable_dt(self) -> float:
        """The largest stable control period of this controller on its env's nominal plant
        (:func:`baselines.stability.max_stable_dt`)."""
        return max_stable_dt(self._config, self.gains)

    def batch(self, obs: Array, friction: Array | None = None) -> Array:
        """Forces ``(..., N, d)`` for observations ``(..., N, size)`` (any leading batch axes);
        with an env built with ``normalize_actions=True``, the actions u / max_force.

        ``friction`` overrides the nominal D^r_i (shape broadcastable to ``(..., N)``).
        """
        obs = np.asarray(obs, dtype=float)
        n = len(self.agents)
        if obs.ndim < 2 or obs.shape[-2:] != (n, self.layout.size):
            raise ValueError(
                f"observations must be shaped (..., {n}, {self.layout.size}), got {obs.shape}"
            )
        barrier = self.barrier is not None
        if friction is None and obs.size and self.gains.k_f == 1.0:  # one compiled pass
            if self._tables is None:  # once per controller: its layout and gains are fixed
                self._tables = _tables(self.layout, self.gains)
            u = passivity_numba.control(
                obs, self._tables, self.layout.velocity_error.start, self._nominal_drive,
                self.gains.D_t, None if barrier else self.action_scale,
                None if barrier else self.bounds,
            )  # fmt: skip
            return self._with_barrier(obs, u) if barrier else u
        fr = self.friction if friction is None else friction
        u = velocity_force(
            self.layout, obs, self.gains, fr, self.target_velocity, printed_sign=self.printed_sign
        )
        u = u + formation_force(self.layout, obs, self.gains)
        return self._finish(obs, u)

    def _finish(self, obs: Array, u: Array, index: Array | None = None) -> Array:
        """The law's force ``u`` (N) as actions: the barrier served first (when on), scaled
        to the env's action units, clipped to the action space (when ``clip``)."""
        if self.barrier is not None:
            return self._with_barrier(obs, u)
        if self.action_scale is not None:  # the env's actions are u / max_force
            u = u * self.action_scale
        if self.bounds is not None:
            lo, hi = self.bounds if index is None else (b[index] for b in self.bounds)
            u = np.clip(u, lo, hi)
        return u

    def _with_barrier(self, obs: Array, u: Array) -> Array:
        """serve_first(barrier force, law force) within ±max_force and the actuator limit."""
        cfg = self._config
        limit, kind = self._limit
        u = serve_first(
            self.barrier.observed_force(self.layout, obs), u, float(cfg.max_force), limit, kind
        )
        return u * self.action_scale if self.action_scale is not None else u

    def __call__(self, observations: dict[str, Array]) -> dict[str, Array]:
        """Forces ``{agent: (d,) float32}`` for the agents of ``observations`` (``{agent:
        (size,)}``, any subset of the agents, as a PettingZoo env returns); ``{}`` → ``{}``."""
        names, index, obs = self._stack(observations)
        if not names:
            return {}
        u = velocity_force(
            self.layout,
            obs,
            self.gains,
            self.friction[index],
            self.target_velocity,
            printed_sign=self.printed_sign,
        )
        u = u + formation_force(self.layout, obs, self.gains)
        u = self._finish(obs, u, index)
        return {a: u[k].astype(np.float32) for k, a in enumerate(names)}

    def _stack(self, observations: dict[str, Array]) -> tuple[list[str], Array, Array]:
        """The agents named, their indices and their observations stacked ``(K, size)``; a
        TypeError or ValueError naming the agent of a non-numeric, wrongly shaped or
        non-finite observation."""
        if not isinstance(observations, Mapping):
            raise TypeError(
                "observations must be a dict agent -> observation (as the env returns; "
                f"batch() takes arrays), got {type(observations).__name__}"
            )
        names = list(observations)
        unknown = [a for a in names if a not in self._index]
        if unknown:
            raise ValueError(f"unknown agents {unknown}; this controller drives {self.agents}")
        size = self.layout.size
        rows = [np.asarray(observations[a]) for a in names]
        for a, row in zip(names, rows, strict=True):
            if row.dtype.kind not in "biuf":
                raise TypeError(f"observations[{a!r}] must be real numbers, got dtype {row.dtype}")
            if row.shape != (size,):
                raise ValueError(
                    f"observations[{a!r}] must have shape ({size},) (the layout's size), "
                    f"got {row.shape}"
                )
        obs = np.array(rows, dtype=float).reshape(len(names), size)
        if not np.isfinite(obs).all():
            bad = [names[k] for k in np.flatnonzero(~np.isfinite(obs).all(axis=1))]
            raise ValueError(f"observations of {bad} are not finite (NaN or inf)")
        return names, np.array([self._index[a] for a in names], dtype=np.intp), obs


def _resolve_barrier(
    barrier: Barrier | bool | None, cfg, layout: ObservationLayout
) -> Barrier | None:
    """The controller's :class:`Barrier` (None: off); ValueError when the env cannot sense it."""
    if barrier is None or barrier is False:
        return None
    if barrier is True:
        barrier = Barrier(radius=float(cfg.collision_radius))
    if not isinstance(barrier, Barrier):
        raise ValueError(
            f"barrier must be True, False or a baselines.barrier.Barrier, got {barrier!r}"
        )
    barrier.check_sensing(layout, float(cfg.sensing_radius))
    return barrier

"""Residual and pure-RL action maps: how a learner's unit action becomes a force.

The learner's action is a_i ∈ [−1, 1]^d per agent. The force applied to agent i is

* ``mode="residual"``: u_i = clip(u^base_i(o_i) + σ_res · a_i, −ū, ū), with u^base the paper's
  passivity controller (:func:`formation_rl.baseline.baseline_controller`) evaluated on the
  agent's own local observation o_i, σ_res the *residual scale* (N) and ū the action-space bound
  ``max_force`` (the clip only keeps the sum a valid action; the actuator itself may saturate
  lower, e.g. under the "saturated" condition, and does so inside the plant);
* ``mode="pure"``: u_i = σ_pure · a_i, no baseline, σ_pure the *pure scale* (N);
* ``mode="passive"``: u_i = clip(u^base_i + s_i σ_res · a_i, −ū, ū), the residual scaled by
  the largest s_i ∈ [0, 1] whose exact work over the step fits agent i's virtual energy tank
  T_i (:mod:`formation_rl.tank`, docs/theory.md §8); the learner also observes T_i / T_max.

Default scales (:func:`default_scales`), in newtons, with ū_act the actuator limit (the
``force_limit`` of the "saturated"/"hard" conditions, else ``max_force``):

* σ_res = min(:data:`RESIDUAL_SCALE`, ū_act) = 1 N normally. Along the baseline's own episodes
  (nominal plant, random starts) |u^base_i| has median ≈ 0 (after convergence), 90th percentile
  ≲ 0.25 N and 99th percentile ≈ 1–3.5 N (the initial transients) on every task; print them
  with ``python scripts/rl_benchmark.py --force-stats``. The hard condition's actuator limit
  is 2 N. So σ_res = 1 N lets the correction be as large as the typical transient control
  action, and half the actuator limit, without letting an untrained policy overwhelm the
  baseline. A zero action reproduces the baseline exactly (its clipped form when ū clips).
* σ_pure = ū_act: the learner can command every force the actuator can produce.

Optional observation augmentation (``augment=True``, residual and passive modes): the learner
sees [o_i, u^base_i] — the agent's local observation with the baseline's force for it appended
(d extra entries, N, before any VecNormalize). This keeps the policy decentralised: u^base_i is
a function of o_i. In passive mode the tank fraction T_i / T_max comes last (one more entry):
the learner's observation is [o_i, (u^base_i), T_i / T_max], still local.

The env wrappers of :mod:`formation_rl.wrappers` and the trained-policy adapter of
:mod:`formation_rl.policy` all apply the map through :func:`compose_force`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces

from formation_rl.tank import DEFAULT_CAPACITY, DEFAULT_INITIAL, EnergyTanks, check_tank

Array = np.ndarray

MODES: tuple[str, ...] = ("residual", "pure", "passive")
#: Modes whose force is built on the baseline u^base.
BASELINE_MODES: tuple[str, ...] = ("residual", "passive")
#: Default residual scale σ_res (N), capped at the actuator limit (module docstring).
RESIDUAL_SCALE = 1.0


@dataclass(frozen=True)
class ActionMap:
    """How a unit action a ∈ [−1, 1]^d becomes a force (see the module docstring).

    Args:
        mode: ``"residual"`` (u = clip(u^base + scale · a, ±bound)), ``"pure"``
            (u = scale · a) or ``"passive"`` (the residual scaled to fit the energy tank).
        scale: σ_res or σ_pure in N (> 0).
        bound: ū, the action-space bound of the wrapped env (N).
        augment: append u^base_i to the learner's observation.
        tank_capacity, tank_initial: T_max and T_0 per agent (J), passive mode only.
    """

    mode: str
    scale: float
    bound: float
    augment: bool = False
    tank_capacity: float | None = None
    tank_initial: float | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        for name in ("scale", "bound"):
            v = getattr(self, name)
            if not (
                isinstance(v, int | float | np.floating)
                and not isinstance(v, bool)
                and np.isfinite(v)
                and v > 0
            ):
                raise ValueError(f"{name} must be a finite number > 0 (N), got {v!r}")
        if self.mode == "pure" and self.scale > self.bound * (1 + 1e-9):
            raise ValueError(
                f"pure scale {self.scale} N exceeds the force bound ±{self.bound} N: the actions "
                "would leave the action space; use a scale ≤ the bound"
            )
        if self.augment and self.mode == "pure":
            raise ValueError(
                "augment=True adds the baseline force; it needs mode='residual' or 'passive'"
            )
        tank = (self.tank_capacity, self.tank_initial)
        if self.mode == "passive":
            if None in tank:
                raise ValueError("mode='passive' needs tank_capacity and tank_initial (J)")
            check_tank(*tank)
        elif tank != (None, None):
            raise ValueError(f"tank_capacity/tank_initial need mode='passive', not {self.mode!r}")

    def extra_obs(self, dim: int) -> int:
        """Entries appended to each agent's observation: d (u^base_i) and/or 1 (T_i/T_max)."""
        return (dim if self.augment else 0) + int(self.mode == "passive")

    def to_dict(self) -> dict[str, Any]:
        out = {
            "mode": self.mode,
            "scale": self.scale,
            "bound": self.bound,
            "augment": self.augment,
        }
        if self.mode == "passive":
            out.update(tank_capacity=self.tank_capacity, tank_initial=self.tank_initial)
        return out


def actuator_limit(config) -> float:
    """ū_act: the actuator's force limit L of the env's conditions (``force_limit``) if it has
    one, else the action-space bound ``max_force``."""
    cond = getattr(config, "conditions", None)
    limit = getattr(cond, "force_limit", None)
    bound = float(config.max_force)
    return bound if limit is None else min(float(limit), bound)


def default_scales(config) -> tuple[float, float]:
    """(σ_res, σ_pure) for an env config: (min(RESIDUAL_SCALE, ū_act), ū_act)."""
    limit = actuator_limit(config)
    return min(RESIDUAL_SCALE, limit), limit


def action_bound(space: spaces.Box) -> float:
    """ū: the (symmetric, uniform) bound of a force action space."""
    high = np.asarray(space.high, dtype=float)
    if not np.allclose(np.asarray(space.low, dtype=float), -high) or np.ptp(high) > 0:
        raise ValueError(f"expected a symmetric box [−ū, ū]^d force space, got {space}")
    return float(high.flat[0])


def make_action_map(
    config,
    bound: float,
    mode: str = "residual",
    scale: float | None = None,
    augment: bool = False,
    tank_capacity: float | None = None,
    tank_initial: float | None = None,
) -> ActionMap:
    """The :class:`ActionMap` of an env config and its force bound ū (the action space's),
    with the default scale unless ``scale`` is given (passive: the residual scale, and the
    default tank of :mod:`formation_rl.tank` unless given)."""
    if getattr(config, "normalize_actions", False):
        raise ValueError(
            "the residual/pure wrappers already give the learner unit actions and map them to "
            "forces; build the env with normalize_actions=False"
        )
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if scale is None:
        res, pure = default_scales(config)
        scale = pure if mode == "pure" else res
    if mode == "passive":
        tank_capacity = DEFAULT_CAPACITY if tank_capacity is None else tank_capacity
        tank_initial = min(DEFAULT_INITIAL, tank_capacity) if tank_initial is None else tank_initial
    return ActionMap(mode, float(scale), float(bound), bool(augment), tank_capacity, tank_initial)


def check_unit_action(action: Array, what: str = "action") -> Array:
    """Validate a learner action: finite and inside [−1, 1] (a ValueError names the entry)."""
    a = np.asarray(action, dtype=float)
    bad = ~np.isfinite(a)
    if bad.any():
        raise ValueError(f"{what} is not finite at index {tuple(np.argwhere(bad)[0].tolist())}")
    over = np.abs(a) > 1.0 + 1e-6
    if over.any():
        idx = tuple(np.argwhere(over)[0].tolist())
        raise ValueError(f"{what} = {a[idx]} at index {idx} is outside the unit box [−1, 1]")
    return a


def compose_force(
    amap: ActionMap,
    base: Array | None,
    action: Array,
    tanks: EnergyTanks | None = None,
    xi: Array | None = None,
) -> Array:
    """The commanded force (..., N, d) from the baseline force and the unit action (batched).

    Passive mode also needs the agents' ``tanks`` (debited here) and their observed velocity
    errors ``xi`` (B, N, d).
    """
    a = check_unit_action(action)
    if amap.mode == "pure":
        return amap.scale * a
    if amap.mode == "passive":
        if tanks is None or xi is None:
            raise ValueError("mode='passive' composes the force with the agents' tanks and ξ_i")
        return tanks.draw(np.asarray(xi, dtype=float), base, amap.scale * a)
    return np.clip(base + amap.scale * a, -amap.bound, amap.bound)


def learner_obs(
    amap: ActionMap, obs: Array, base: Array | None = None, tank_fraction: Array | None = None
) -> Array:
    """What the learner sees, float32 ``(..., N, size + extra)``: [o_i, (u^base_i),
    (T_i / T_max)] (module docstring); ``tank_fraction`` has the leading axes ``(..., N)``."""
    parts = [np.asarray(obs)]
    if amap.augment:
        parts.append(base)
    if amap.mode == "passive":
        parts.append(np.reshape(tank_fraction, (*np.shape(obs)[:-1], 1)))
    if len(parts) == 1:
        return np.asarray(obs, dtype=np.float32)
    return np.concatenate(parts, axis=-1).astype(np.float32)

"""Environment configuration: one frozen, validated dataclass built from the env's kwargs."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from formation_envs.conditions import UNSET, Conditions, check_conditions, resolve_conditions
from formation_envs.formation import _INVARIANCE, Formation, closest_pair
from formation_envs.tasks import TASKS, Task

Array = np.ndarray

#: Default control period (s).
DEFAULT_DT = 0.05
#: Agents closer than this (m) end the episode: bearings and angles become undefined.
DEFAULT_COLLISION_RADIUS = 0.05
#: Default bound of the force action space (N); an action outside it is an error.
DEFAULT_MAX_FORCE = 100.0
#: Std of the random start's per-agent offset, as a fraction of the mean constraint length.
DEFAULT_START_NOISE = 0.3


@dataclass(frozen=True, eq=False)
class EnvConfig:
    """Everything that defines an episode distribution. Arrays are per agent (N,) or (N, d).

    ``masses``/``friction`` are the *nominal* m̄_i, D̄^r_i that controllers are told; under model
    mismatch the plant's own values are drawn per episode (``engine.sim.masses``).
    ``max_force`` is the action-space bound (the actuator limit L when ``conditions.force_limit``
    is set). ``conditions``: the resolved :class:`~formation_envs.conditions.Conditions`.
    """

    task: Task
    preset: str | None
    formation: Formation
    initial_positions: Array | None  # None: random start at every reset
    target_velocity: Array
    masses: Array
    friction: Array
    dt: float
    max_steps: int
    collision_radius: float
    max_force: float
    start_noise: float
    effort_weight: float
    conditions: Conditions = field(default_factory=Conditions)

    @property
    def n_agents(self) -> int:
        return self.formation.n_agents

    @property
    def dim(self) -> int:
        return self.formation.dim


def _per_agent(name: str, value, n: int, default: float, positive: bool) -> Array:
    arr = np.full(n, default, dtype=float) if value is None else np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{name} must be a number or {n} numbers (one per agent), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    if positive and np.any(arr <= 0):
        raise ValueError(f"{name} must be > 0 for every agent, got {arr}")
    if not positive and np.any(arr < 0):
        raise ValueError(f"{name} must be ≥ 0 for every agent, got {arr}")
    return arr


def check_positions(positions, n: int, d: int, collision_radius: float, name: str) -> Array:
    """Validate an (N, d) position array: shape, finiteness, no agents closer than the radius."""
    pos = np.asarray(positions, dtype=float)
    if pos.shape != (n, d):
        raise ValueError(f"{name} must have shape {(n, d)}, got {pos.shape}")
    if not np.all(np.isfinite(pos)):
        raise ValueError(f"{name} must be finite, got {pos}")
    dist, i, j = closest_pair(pos)
    if dist < collision_radius:
        raise ValueError(
            f"{name}: agents {i} and {j} are {dist:.3g} apart, closer than "
            f"the collision radius {collision_radius} (coincident agents have no bearing or angle)"
        )
    return pos


def make_config(
    task_name: str,
    *,
    preset: str | None = None,
    formation: Formation | None = None,
    initial_positions=None,
    target_velocity=None,
    masses=None,
    friction=None,
    dt: float = DEFAULT_DT,
    max_steps: int | None = None,
    collision_radius: float = DEFAULT_COLLISION_RADIUS,
    max_force: float = DEFAULT_MAX_FORCE,
    start_noise: float = DEFAULT_START_NOISE,
    effort_weight: float = 0.01,
    allow_flexible: bool = False,
    conditions: str | Conditions | dict[str, Any] | None = None,
    force_limit: Any = UNSET,
    force_limit_kind: Any = UNSET,
    mass_range: Any = UNSET,
    friction_range: Any = UNSET,
    obs_noise_std: Any = UNSET,
    wind: Any = UNSET,
    gust_std: Any = UNSET,
    gust_tau: Any = UNSET,
    delay_steps: Any = UNSET,
    failure: Any = UNSET,
) -> EnvConfig:
    """Resolve the env's keyword arguments into a validated :class:`EnvConfig`.

    ``conditions`` (a :data:`~formation_envs.conditions.BENCHMARK_CONDITIONS` name, a
    :class:`~formation_envs.conditions.Conditions` or a dict) sets the realistic conditions;
    each individual option keyword (``force_limit=`` … ``failure=``) overrides its field.
    """
    task = TASKS[task_name]
    if preset is not None and preset not in task.presets:
        raise ValueError(
            f"unknown preset {preset!r} for the {task_name} task; choose from "
            f"{sorted(task.presets)} or None (random start)"
        )
    if preset is not None and formation is not None:
        raise ValueError("give either preset= or formation=, not both")
    example = task.presets[preset or task.default_preset]
    if formation is None:
        formation = example.formation
    elif not isinstance(formation, Formation):
        raise TypeError(f"formation must be a formation_envs.Formation, got {type(formation)}")
    else:
        task.check_formation(formation)
    if not formation.rigidity().is_rigid:
        if not allow_flexible:
            formation.require_rigid(f"the {task_name} task")
        warnings.warn(f"formation is {formation.rigidity()}: its shape is not unique", stacklevel=3)
    n, d = formation.n_agents, formation.dim

    for name, val in (("dt", dt), ("collision_radius", collision_radius), ("max_force", max_force)):
        if not (np.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {val!r}")
    if not (np.isfinite(start_noise) and start_noise >= 0):
        raise ValueError(f"start_noise must be ≥ 0, got {start_noise!r}")
    if not (np.isfinite(effort_weight) and effort_weight >= 0):
        raise ValueError(f"effort_weight must be ≥ 0, got {effort_weight!r}")
    if max_steps is None:
        max_steps = int(round(example.horizon / dt))
    if int(max_steps) != max_steps or max_steps < 1:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")

    v = example.target_velocity if target_velocity is None else target_velocity
    v = np.asarray(v, dtype=float)
    if target_velocity is None and v.shape[0] < d:  # custom 3-D formation: the preset's v*, z = 0
        v = np.concatenate([v, np.zeros(d - v.shape[0])])
    if v.shape != (d,) or not np.all(np.isfinite(v)):
        raise ValueError(f"target_velocity must be {d} finite numbers, got {v!r}")

    cond = resolve_conditions(
        conditions,
        force_limit=force_limit,
        force_limit_kind=force_limit_kind,
        mass_range=mass_range,
        friction_range=friction_range,
        obs_noise_std=obs_noise_std,
        wind=wind,
        gust_std=gust_std,
        gust_tau=gust_tau,
        delay_steps=delay_steps,
        failure=failure,
    )
    nominal_friction = _per_agent("friction", friction, n, 0.0, positive=False)
    check_conditions(
        cond,
        n_agents=n,
        dim=d,
        max_steps=int(max_steps),
        dt=float(dt),
        nominal_friction=nominal_friction,
    )
    if cond.saturates:
        if cond.force_limit > max_force:
            raise ValueError(
                f"force_limit {cond.force_limit:g} exceeds max_force {max_force:g}: the actuator "
                "limit becomes the action-space bound, so it must not be larger"
            )
        max_force = cond.force_limit

    if initial_positions is None and preset is not None and formation is example.formation:
        initial_positions = example.initial_positions
    if initial_positions is not None:
        initial_positions = check_positions(
            initial_positions, n, d, collision_radius, "initial_positions"
        )
    return EnvConfig(
        task=task,
        preset=preset,
        formation=formation,
        initial_positions=initial_positions,
        target_velocity=v,
        masses=_per_agent("masses", masses, n, 1.0, positive=True),
        friction=nominal_friction,
        dt=float(dt),
        max_steps=int(max_steps),
        collision_radius=float(collision_radius),
        max_force=float(max_force),
        start_noise=float(start_noise),
        effort_weight=float(effort_weight),
        conditions=cond,
    )


def random_placement(formation: Formation, rng: np.random.Generator) -> Array:
    """The reference shape moved by a random motion it is invariant to (SPEC §5)."""
    pos = formation.reference_positions
    d = formation.dim
    rotation = all(_INVARIANCE[k][0] for k in formation.kinds)
    scaling = all(_INVARIANCE[k][1] for k in formation.kinds)
    if rotation:
        # a uniformly random proper rotation (QR of a Gaussian matrix, sign-fixed)
        qmat, rmat = np.linalg.qr(rng.normal(size=(d, d)))
        qmat = qmat * np.sign(np.diag(rmat))
        if np.linalg.det(qmat) < 0:
            qmat[:, 0] = -qmat[:, 0]
        pos = pos @ qmat.T
    if scaling:
        pos = pos * rng.uniform(0.7, 1.4)
    return pos + rng.uniform(-2.0, 2.0, size=d)


def sample_start(config: EnvConfig, rng: np.random.Generator) -> Array:
    """A random start: a random placement of the target shape plus Gaussian offsets."""
    f = config.formation
    i, j = f.sensing_pairs.T
    ref = f.reference_positions
    scale = float(np.mean(np.linalg.norm(ref[j] - ref[i], axis=1)))
    for _ in range(1000):
        placed = random_placement(f, rng)  # draw order: placement, then offsets
        pos = placed + rng.normal(scale=config.start_noise * scale, size=ref.shape)
        if closest_pair(pos)[0] > 4 * config.collision_radius:
            return pos
    raise RuntimeError("could not sample a start without near-collisions; lower start_noise")

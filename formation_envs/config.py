"""Environment configuration: one frozen, validated dataclass built from the env's kwargs."""

from __future__ import annotations

import inspect
import math
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Any

import numpy as np

from formation_envs.conditions import (
    CONDITION_FIELDS,
    CONDITION_TABLE,
    UNSET,
    Conditions,
    _number,
    check_conditions,
    conditions_doc,
    resolve_conditions,
)
from formation_envs.errors import (
    ArgumentTypeError,
    ConfigError,
    FormationError,
    UnknownArgumentError,
    UnknownNameError,
    did_you_mean,
)
from formation_envs.formation import _INVARIANCE, Formation, closest_pair
from formation_envs.observation import ObservationLayout
from formation_envs.tasks import Task, get_task

Array = np.ndarray

#: Default control period (s).
DEFAULT_DT = 0.05
#: Agents closer than this (m) end the episode: bearings and angles become undefined.
DEFAULT_COLLISION_RADIUS = 0.05
#: Default bound of the force action space (N); an action outside it is an error. It covers the
#: paper controller's forces from every paper preset (at most 6 N per component) and the 99th
#: percentile of its forces from random starts on every task (≤ 5 N nominal; ≤ 15 N with delay),
#: 5 × the "hard" actuator limit of 2 N (the task docstrings' Action Space section).
DEFAULT_MAX_FORCE = 10.0
#: Std of the random start's per-agent offset, as a fraction of the mean constraint length.
DEFAULT_START_NOISE = 0.3
#: Largest ``max_steps`` (explicit, or the default horizon / dt).
MAX_EPISODE_STEPS = 10**9
#: Largest ``max_force``: the action space is float32.
MAX_FORCE_BOUND = float(np.finfo(np.float32).max)
#: A random start keeps every two agents more than this many collision radii apart.
START_CLEARANCE = 4.0
#: Largest magnitude of a position coordinate (m), target-velocity component (m/s), mass (kg),
#: friction coefficient (N·s/m), control period dt (s), effort weight, observation-noise σ and
#: the formation's reference shape, nominal or drawn under model mismatch. Within it
#: a start's float32 observations (the largest, a squared-distance error, stays below 1e20 ≪
#: 3.4e38) and float64 energies, rewards and ZOH coefficients are finite; a larger value is a
#: ConfigError naming the argument, at construction (or at reset, for a reset option).
MAX_MAGNITUDE = 1e9
#: A random start's Gaussian offsets are bounded by this many standard deviations (in
#: :data:`MAX_MAGNITUDE`'s check; a larger draw has probability below 1e-20).
START_NOISE_SIGMAS = 10.0
#: The training rewards (``reward=``; docs/theory.md §9 and §12): ``"cost"`` r_k = −dt · c_k, the
#: honest cost every evaluation measures, and ``"log"`` r_k = −dt · log(1 + min(c_k, C) / s),
#: with an early end once c_k > C.
REWARDS = ("cost", "log")
#: Default cost scale s of ``reward="log"``: log(1 + c/s) ≈ c/s for per-step costs c ≪ s.
DEFAULT_REWARD_SCALE = 1.0
#: Default divergence threshold C of ``reward="log"``: an episode whose per-step cost c_k
#: exceeds it ends (terminated), charged the rest of its horizon at log(1 + C/s). It is over
#: 10 × the paper baseline's largest per-step cost on the benchmark's episodes of every task,
#: nominal and "hard" (tests/test_reward.py), so the baseline's episodes never end on it.
DEFAULT_DIVERGENCE_COST = 1000.0
#: Which agents end the episode by coming closer than ``collision_radius`` (``collisions=``):
#: ``"constrained"`` agents sharing a constraint (where bearings and angles become undefined;
#: the v0 default), ``"any"`` every two agents.
COLLISION_RULES = ("constrained", "any")
#: Default sensing radius ρ of the neighbour slots (m): twice the default barrier range
#: (``baselines.barrier.Barrier``), so that every agent the barrier acts on is sensed.
DEFAULT_SENSING_RADIUS = 1.0

_ARRAY_FIELDS = ("initial_positions", "target_velocity", "masses", "friction")


def _frozen(value: Array | None) -> Array | None:
    """A read-only float copy (the config never aliases the caller's arrays)."""
    if value is None:
        return None
    out = np.array(value, dtype=float)
    out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)
class EnvConfig:
    """Everything that defines an episode distribution. Arrays are per agent (N,) or (N, d),
    read-only copies of what was passed.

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
    normalize_actions: bool = False
    reward: str = "cost"
    reward_scale: float | None = None  # s of reward="log", else None
    divergence_cost: float | None = None  # C of reward="log", else None
    collisions: str = "constrained"  # COLLISION_RULES
    neighbours: int = 0  # k nearest-agent slots in every observation
    sensing_radius: float = DEFAULT_SENSING_RADIUS  # ρ of the neighbour slots (m)

    def __post_init__(self) -> None:
        for name in _ARRAY_FIELDS:
            object.__setattr__(self, name, _frozen(getattr(self, name)))

    def honest(self) -> EnvConfig:
        """This configuration with the honest reward ``"cost"`` (r_k = −dt · c_k plus the
        termination charge): what every evaluation measures (docs/theory.md §12)."""
        if self.reward == "cost":
            return self
        return replace(self, reward="cost", reward_scale=None, divergence_cost=None)

    @property
    def action_bound(self) -> float:
        """The action space's bound: 1 with ``normalize_actions`` (a = u / max_force), else
        ``max_force`` (the action is the force u in newtons)."""
        return 1.0 if self.normalize_actions else self.max_force

    @property
    def n_agents(self) -> int:
        return self.formation.n_agents

    @property
    def dim(self) -> int:
        return self.formation.dim

    @cached_property
    def layout(self) -> ObservationLayout:
        """Named slices of an agent's observation (d, slots for the largest degree, the type
        one-hot's width, the neighbour slots)."""
        return ObservationLayout.for_formation(self.formation, self.neighbours)

    @property
    def collision_key(self) -> str:
        """The info whose value below ``collision_radius`` ends the episode."""
        return "min_distance" if self.collisions == "any" else "min_constraint_distance"


@contextmanager
def _as_config_error(name: str) -> Iterator[None]:
    """A plain ``ValueError`` inside becomes a :class:`ConfigError` prefixed with ``name``."""
    try:
        yield
    except FormationError:
        raise
    except ValueError as exc:
        raise ConfigError(f"{name}: {exc}") from None


def _float_array(name: str, value: Any) -> Array:
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be numbers, got {value!r}") from None


def _per_agent(name: str, value, n: int, default: float, positive: bool) -> Array:
    arr = np.full(n, default, dtype=float) if value is None else _float_array(name, value)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ConfigError(
            f"{name} must be a number or {n} numbers (one per agent), got {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name} must be finite, got {arr}")
    _check_magnitude(name, arr)
    if positive and np.any(arr <= 0):
        raise ConfigError(f"{name} must be > 0 for every agent, got {arr}")
    if not positive and np.any(arr < 0):
        raise ConfigError(f"{name} must be ≥ 0 for every agent, got {arr}")
    return arr


def _check_magnitude(name: str, value: Array | float, unit: str = "") -> None:
    """ConfigError unless every |value| ≤ :data:`MAX_MAGNITUDE`."""
    worst = float(np.max(np.abs(value), initial=0.0))
    if worst > MAX_MAGNITUDE:
        raise ConfigError(
            f"{name} must have magnitude ≤ {MAX_MAGNITUDE:g}{unit} "
            f"(formation_envs.config.MAX_MAGNITUDE: beyond it observations or energies "
            f"overflow), got {worst:.3g}"
        )


def check_positions(positions, n: int, d: int, collision_radius: float, name: str) -> Array:
    """Validate an (N, d) position array: shape, finiteness, no agents closer than the radius."""
    pos = _float_array(name, positions)
    if pos.shape != (n, d):
        raise ConfigError(f"{name} must have shape {(n, d)}, got {pos.shape}")
    if not np.all(np.isfinite(pos)):
        raise ConfigError(f"{name} must be finite, got {pos}")
    _check_magnitude(name, pos, " m")
    dist, i, j = closest_pair(pos)
    if dist < collision_radius:
        raise ConfigError(
            f"{name}: agents {i} and {j} are {dist:.3g} apart, closer than "
            f"the collision radius (collision_radius = {collision_radius}; coincident agents "
            "have no bearing or angle)"
        )
    return pos


def _check_max_steps(max_steps: Any, given_as: str = "max_steps") -> int:
    ok = isinstance(max_steps, int | np.integer | float | np.floating) and not isinstance(
        max_steps, bool
    )
    if ok:
        x = float(max_steps)
        ok = math.isfinite(x) and x == int(x) and 1 <= x <= MAX_EPISODE_STEPS
    if not ok:
        raise ConfigError(
            f"{'' if given_as == 'max_steps' else given_as + ': '}max_steps must be a positive "
            f"integer ≤ {MAX_EPISODE_STEPS}, got {max_steps!r}"
        )
    return int(max_steps)


def _default_max_steps(horizon: float, dt: float) -> int:
    """round(horizon / dt), with errors that name dt (no max_steps was given)."""
    steps = horizon / dt
    if not steps <= MAX_EPISODE_STEPS:
        raise ConfigError(
            f"dt = {dt!r} s is too small: the default max_steps = horizon / dt = {steps:.3g} "
            f"(horizon {horizon:g} s) exceeds {MAX_EPISODE_STEPS}; pass max_steps= or a larger dt"
        )
    if round(steps) < 1:
        raise ConfigError(
            f"dt = {dt!r} s is longer than the episode horizon {horizon:g} s (the default "
            "max_steps would be 0); pass max_steps= or a smaller dt"
        )
    return int(round(steps))


#: make_config's own keywords besides the condition options (for the unknown-keyword message).
_BASE_KEYWORDS = (
    "preset",
    "formation",
    "n_agents",
    "dim",
    "initial_positions",
    "target_velocity",
    "masses",
    "friction",
    "dt",
    "max_steps",
    "max_cycles",
    "collision_radius",
    "max_force",
    "start_noise",
    "effort_weight",
    "allow_flexible",
    "conditions",
    "normalize_actions",
    "reward",
    "reward_scale",
    "divergence_cost",
    "collisions",
    "neighbours",
    "sensing_radius",
)


def make_config(
    task_name: str,
    *,
    preset: str | None = None,
    formation: Formation | None = None,
    n_agents: int | None = None,
    dim: int | None = None,
    initial_positions=None,
    target_velocity=None,
    masses=None,
    friction=None,
    dt: float = DEFAULT_DT,
    max_steps: int | None = None,
    max_cycles: int | None = None,
    collision_radius: float = DEFAULT_COLLISION_RADIUS,
    max_force: float = DEFAULT_MAX_FORCE,
    start_noise: float = DEFAULT_START_NOISE,
    effort_weight: float = 0.01,
    allow_flexible: bool = False,
    conditions: str | Conditions | dict[str, Any] | None = None,
    normalize_actions: bool = False,
    reward: str = "cost",
    reward_scale: float | None = None,
    divergence_cost: float | None = None,
    collisions: str = "constrained",
    neighbours: int | str = 0,
    sensing_radius: float = DEFAULT_SENSING_RADIUS,
    **condition_options: Any,
) -> EnvConfig:
    """Resolve the env's keyword arguments into a validated :class:`EnvConfig`.

    ``max_cycles`` is PettingZoo's name of ``max_steps`` (give one, or both equal).
    ``n_agents`` (and ``dim``, default 2) build the task's rigid N-agent formation
    (:meth:`~formation_envs.tasks.Task.sized_formation`), started at random.
    ``reward`` (:data:`REWARDS`) is the training reward: ``"cost"`` (the honest −dt · c_k) or
    ``"log"`` (−dt · log(1 + min(c_k, C) / s), ending once c_k > C, with s = ``reward_scale``
    and C = ``divergence_cost``; docs/theory.md §12).
    ``collisions`` (:data:`COLLISION_RULES`): which pairs closer than ``collision_radius`` end
    the episode. ``neighbours`` k ≥ 0 (``"all"``: N − 1) appends the k nearest agents within
    ``sensing_radius`` to every observation (``formation_envs.observation``; what the collision
    barrier senses).
    """
    unknown = sorted(set(condition_options) - set(CONDITION_FIELDS))
    if unknown:
        hint = did_you_mean(unknown[0], _BASE_KEYWORDS + CONDITION_FIELDS)
        raise UnknownArgumentError(
            f"unknown keyword argument {unknown[0]!r}{hint} for the {task_name} task"
        )
    task = get_task(task_name)
    if preset is not None and not isinstance(preset, str):
        raise ArgumentTypeError(
            f"preset must be a preset name {sorted(task.presets)} or None, got {preset!r}"
        )
    if not isinstance(allow_flexible, bool | np.bool_):
        raise ArgumentTypeError(f"allow_flexible must be True or False, got {allow_flexible!r}")
    if preset is not None and preset not in task.presets:
        raise UnknownNameError(
            f"unknown preset {preset!r}{did_you_mean(preset, task.presets)} for the "
            f"{task_name} task; choose from {sorted(task.presets)} or None (random start)"
        )
    if preset is not None and formation is not None:
        raise ConfigError("give either preset= or formation=, not both")
    example = task.presets[preset or task.default_preset]
    if n_agents is not None or dim is not None:
        if preset is not None or formation is not None:
            raise ConfigError(
                "n_agents=/dim= build the task's own formation: give them or preset=/formation=, "
                "not both"
            )
        with _as_config_error("n_agents/dim"):
            formation = task.sized_formation(
                example.formation.n_agents if n_agents is None else n_agents,
                2 if dim is None else dim,
            )
    if formation is None:
        formation = example.formation
    elif not isinstance(formation, Formation):
        raise ArgumentTypeError(
            f"formation must be a formation_envs.Formation, got {type(formation)}"
        )
    else:
        with _as_config_error("formation"):  # Task raises a plain ValueError
            task.check_formation(formation)
    if not formation.rigidity().is_rigid:
        if not allow_flexible:
            with _as_config_error("formation"):
                formation.require_rigid(f"the {task_name} task")
        warnings.warn(f"formation is {formation.rigidity()}: its shape is not unique", stacklevel=3)
    n, d = formation.n_agents, formation.dim

    dt = _number("dt", dt, strict=True)
    collision_radius = _number("collision_radius", collision_radius, strict=True)
    max_force = _number("max_force", max_force, strict=True)
    if max_force > MAX_FORCE_BOUND:
        raise ConfigError(
            f"max_force must be ≤ {MAX_FORCE_BOUND:.4g} (the float32 action space), "
            f"got {max_force!r}"
        )
    start_noise = _number("start_noise", start_noise)
    effort_weight = _number("effort_weight", effort_weight)
    steps_name = "max_steps"
    if max_cycles is not None:
        if max_steps is not None and max_cycles != max_steps:
            raise ConfigError(
                f"max_cycles={max_cycles!r} and max_steps={max_steps!r} differ: max_cycles is "
                "PettingZoo's name of max_steps; give one of them"
            )
        max_steps, steps_name = max_cycles, "max_cycles"
    if not isinstance(normalize_actions, bool | np.bool_):
        raise ArgumentTypeError(
            f"normalize_actions must be True or False, got {normalize_actions!r}"
        )
    _check_magnitude("dt", dt, " s")
    _check_magnitude("effort_weight", effort_weight)
    reward, reward_scale, divergence_cost = check_reward(reward, reward_scale, divergence_cost)
    collisions, neighbours, sensing_radius = check_proximity(
        collisions, neighbours, sensing_radius, n
    )
    if max_steps is None:
        max_steps = _default_max_steps(example.horizon, dt)
    max_steps = _check_max_steps(max_steps, steps_name)

    v = example.target_velocity if target_velocity is None else target_velocity
    v = _float_array("target_velocity", v)
    if target_velocity is None and v.shape[0] < d:  # custom 3-D formation: the preset's v*, z = 0
        v = np.concatenate([v, np.zeros(d - v.shape[0])])
    if v.shape != (d,) or not np.all(np.isfinite(v)):
        raise ConfigError(f"target_velocity must be {d} finite numbers, got {v!r}")
    _check_magnitude("target_velocity", v, " m/s")

    cond = resolve_conditions(conditions, **condition_options)
    nominal_friction = _per_agent("friction", friction, n, 0.0, positive=False)
    check_conditions(
        cond, n_agents=n, dim=d, max_steps=max_steps, dt=dt, nominal_friction=nominal_friction
    )
    if cond.saturates:
        if cond.force_limit > max_force:
            raise ConfigError(
                f"force_limit {cond.force_limit:g} exceeds max_force {max_force:g}: the actuator "
                "limit becomes the action-space bound, so it must not be larger"
            )
        max_force = cond.force_limit

    start_name = "initial_positions"
    if initial_positions is None and preset is not None and formation is example.formation:
        initial_positions = example.initial_positions
        start_name = f"the start of preset {preset!r}"
    if initial_positions is not None:
        initial_positions = check_positions(initial_positions, n, d, collision_radius, start_name)
    config = EnvConfig(
        task=task,
        preset=preset,
        formation=formation,
        initial_positions=initial_positions,
        target_velocity=v,
        masses=_per_agent("masses", masses, n, 1.0, positive=True),
        friction=nominal_friction,
        dt=dt,
        max_steps=max_steps,
        collision_radius=collision_radius,
        max_force=max_force,
        start_noise=start_noise,
        effort_weight=effort_weight,
        conditions=cond,
        normalize_actions=bool(normalize_actions),
        reward=reward,
        reward_scale=reward_scale,
        divergence_cost=divergence_cost,
        collisions=collisions,
        neighbours=neighbours,
        sensing_radius=sensing_radius,
    )
    _check_plant_and_start(config)
    if initial_positions is None:  # random starts: fail now, not at the first reset()
        sample_start(config, np.random.default_rng(0))
    return config


def check_proximity(
    collisions: Any, neighbours: Any, sensing_radius: Any, n_agents: int
) -> tuple[str, int, float]:
    """``(collisions, k, ρ)`` validated: a rule of :data:`COLLISION_RULES`, 0 ≤ k ≤ N − 1
    (``"all"``: N − 1) and a positive sensing radius (+inf allowed: every agent is sensed)."""
    if not isinstance(collisions, str):
        raise ArgumentTypeError(f"collisions must be one of {COLLISION_RULES}, got {collisions!r}")
    if collisions not in COLLISION_RULES:
        raise UnknownNameError(
            f"unknown collisions rule {collisions!r}{did_you_mean(collisions, COLLISION_RULES)}; "
            f"choose from {COLLISION_RULES}"
        )
    if neighbours == "all":
        neighbours = n_agents - 1
    if isinstance(neighbours, bool) or not isinstance(neighbours, int | np.integer):
        raise ArgumentTypeError(f"neighbours must be an integer ≥ 0 or 'all', got {neighbours!r}")
    if not 0 <= neighbours <= n_agents - 1:
        raise ConfigError(
            f"neighbours must lie in 0..{n_agents - 1} (the other agents of this "
            f"{n_agents}-agent formation), got {neighbours}"
        )
    if isinstance(sensing_radius, bool) or not isinstance(
        sensing_radius, int | float | np.integer | np.floating
    ):
        raise ArgumentTypeError(
            f"sensing_radius must be a number of metres, got {sensing_radius!r}"
        )
    rho = float(sensing_radius)
    if not rho > 0:  # also NaN
        raise ConfigError(f"sensing_radius must be > 0 (m), got {sensing_radius!r}")
    return collisions, int(neighbours), rho


def check_reward(
    reward: Any, reward_scale: Any = None, divergence_cost: Any = None
) -> tuple[str, float | None, float | None]:
    """``(reward, s, C)`` validated: s and C (defaults :data:`DEFAULT_REWARD_SCALE`,
    :data:`DEFAULT_DIVERGENCE_COST`) are positive finite numbers given only with ``"log"``."""
    if not isinstance(reward, str):
        raise ArgumentTypeError(f"reward must be one of {REWARDS}, got {reward!r}")
    if reward not in REWARDS:
        raise UnknownNameError(
            f"unknown reward {reward!r}{did_you_mean(reward, REWARDS)}; choose from {REWARDS}"
        )
    if reward == "cost":
        for name, value in (("reward_scale", reward_scale), ("divergence_cost", divergence_cost)):
            if value is not None:
                raise ConfigError(
                    f"{name} is a parameter of reward='log'; the honest reward='cost' has none"
                )
        return reward, None, None
    scale = DEFAULT_REWARD_SCALE if reward_scale is None else reward_scale
    limit = DEFAULT_DIVERGENCE_COST if divergence_cost is None else divergence_cost
    scale = _number("reward_scale", scale, strict=True)
    limit = _number("divergence_cost", limit, strict=True)
    _check_magnitude("reward_scale", scale)
    _check_magnitude("divergence_cost", limit)
    return reward, scale, limit


def _check_plant_and_start(config: EnvConfig) -> None:
    """:data:`MAX_MAGNITUDE` on what the arguments imply: the formation's reference shape, the
    plant drawn under model mismatch, the observation noise and the reach of random starts."""
    ref = config.formation.reference_positions
    extent = float(np.max(np.linalg.norm(ref - ref.mean(axis=0), axis=1)))
    _check_magnitude("formation (its reference shape's radius)", extent, " m")
    cond = config.conditions
    lightest, most_friction = config.masses, config.friction
    if cond.mass_range is not None:
        lo, hi = cond.mass_range
        heaviest = config.masses * hi
        _check_magnitude("masses × mass_range[1] (the heaviest drawn plant mass)", heaviest)
        lightest = config.masses * lo
    if cond.friction_range is not None:
        most_friction = config.friction + cond.friction_range[1]
        _check_magnitude(
            "friction + friction_range[1] (the largest drawn plant friction)", most_friction
        )
    with np.errstate(over="ignore"):  # the ZOH's a·dt = D^r/m · dt must be a finite number
        rate = most_friction / lightest * config.dt
    if not np.all(np.isfinite(rate)):
        raise ConfigError(
            "masses are too small for this friction: friction / masses · dt overflows float64 "
            f"(lightest plant mass {float(np.min(lightest)):.3g} kg); raise masses or lower "
            "friction"
        )
    _check_magnitude("obs_noise_std", cond.obs_noise_std)
    if config.initial_positions is None:  # random_placement: |scale · R ref + shift|
        i, j = config.formation.sensing_pairs.T
        length = float(np.mean(np.linalg.norm(ref[j] - ref[i], axis=1)))
        noise = START_NOISE_SIGMAS * config.start_noise * length
        reach = 1.4 * float(np.max(np.linalg.norm(ref, axis=1))) + 2.0 + noise
        if reach > MAX_MAGNITUDE:
            raise ConfigError(
                f"start_noise = {config.start_noise:g} is too large: random starts reach "
                f"{reach:.3g} m, beyond formation_envs.config.MAX_MAGNITUDE = {MAX_MAGNITUDE:g} "
                "(observations would overflow); lower start_noise or pass initial_positions"
            )


def _make_config_signature() -> inspect.Signature:
    """make_config's signature with the condition options as named keywords (for help())."""
    sig = inspect.signature(make_config)
    params = [p for p in sig.parameters.values() if p.kind is not p.VAR_KEYWORD]
    params += [
        inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=UNSET, annotation=f.type)
        for f in CONDITION_TABLE
    ]
    return sig.replace(parameters=params)


make_config.__signature__ = _make_config_signature()  # type: ignore[attr-defined]
make_config.__doc__ += (
    "\n\n    ``conditions`` (a :data:`~formation_envs.conditions.BENCHMARK_CONDITIONS` name, a "
    "\n    :class:`~formation_envs.conditions.Conditions` or a dict) sets the realistic "
    "conditions;\n    each option keyword below overrides its field:\n\n" + conditions_doc()
)


def random_placement(formation: Formation, rng: np.random.Generator) -> Array:
    """The reference shape moved by a random motion it is invariant to (docs/theory.md §5)."""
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
        if closest_pair(pos)[0] > START_CLEARANCE * config.collision_radius:
            return pos
    raise ConfigError(
        f"collision_radius {config.collision_radius:g} is too large for this formation: a random "
        f"start keeps every two agents more than {START_CLEARANCE:g} · collision_radius apart, and "
        "none could be drawn; lower collision_radius or start_noise, or pass initial_positions"
    )

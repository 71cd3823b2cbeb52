"""Realistic conditions: actuator saturation, model mismatch, sensor noise, disturbances, delay
and agent failure (docs/conditions.md). All off by default; the nominal env is unchanged.

:class:`Conditions` is the frozen, validated specification (one per env, on
``env.unwrapped.config.conditions``); :data:`BENCHMARK_CONDITIONS` names the fixed bundles used by
every comparison. Their batched runtime (:mod:`formation_envs.perturbations`) lives inside the
:class:`~formation_envs.engine.Engine`, so every env form gets them.

Per agent i, with the commanded force u_i (the action) and the plant of docs/theory.md §1:

* **saturation** ``force_limit`` L: applied force ũ_i = u_i · min(1, L/|u_i|) (``"norm"``) or
  clip(u_i, −L, L) (``"box"``); the action space becomes [−L, L]^d;
* **mismatch**: the plant's m_i = m̄_i · U(mass_range), D^r_i = D̄^r_i + U(friction_range), drawn
  per episode, while ``config.masses``/``config.friction`` keep the nominal m̄, D̄^r;
* **disturbance** f_i = wind + g_i, with an Ornstein–Uhlenbeck gust per agent,
  g(t+dt) = e^{−dt/τ} g(t) + σ √(1 − e^{−2dt/τ}) n, n ~ N(0, I), stationary std σ = ``gust_std``;
  the plant sees ũ_i + f_i, held over the control period (exact ZOH);
* **noise**: every relative measurement q_j − q_i, q̇_j − q̇_i an agent takes (once per ordered
  pair and step, shared by the slots that use it) and its own ξ_i get N(0, σ²) added,
  σ = ``obs_noise_std``; the slot errors are computed from the noisy measurements;
* **delay** k = ``delay_steps``: relative measurements come from the state k control steps ago
  (before the episode the agents held their start state); the own velocity error is current;
* **failure**: from control step k_f = ⌈t_f/dt⌉ one agent applies no force (a ballistic point
  mass); every constraint it belongs to drops out of the observations, H^cl and the errors.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from formation_envs.errors import ConfigError, UnknownNameError, did_you_mean, unknown_name

Array = np.ndarray

FORCE_LIMIT_KINDS: tuple[str, ...] = ("norm", "box")
FAILURE_MODES: tuple[str, ...] = ("inert", "removed")
#: A random failure time is uniform in this fraction of the episode duration max_steps · dt.
FAILURE_WINDOW: tuple[float, float] = (0.25, 0.5)
#: Largest ``delay_steps`` (it must also be below ``max_steps``): the delay buffer holds k + 1
#: states per copy.
MAX_DELAY_STEPS = 1000


class _Unset:
    """Marker for "keyword not given" (``None`` means "off" for some options)."""

    _instance: _Unset | None = None

    def __new__(cls) -> _Unset:
        if cls._instance is None:
            cls._instance = super().__new__(cls)
        return cls._instance

    def __repr__(self) -> str:
        return "UNSET"


UNSET: Any = _Unset()


# --------------------------------------------------------------------------------------------
# Validators: (name, value) -> the normalised value, or a ConfigError naming ``name``
# --------------------------------------------------------------------------------------------


def _number(name: str, value: Any, *, low: float = 0.0, strict: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfigError(f"{name} must be a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x) or x < low or (strict and x == low):
        sign = ">" if strict else "≥"
        raise ConfigError(f"{name} must be a finite number {sign} {low}, got {value!r}")
    return x


def _nonnegative(name: str, value: Any) -> float:
    return _number(name, value)


def _positive(name: str, value: Any) -> float:
    return _number(name, value, strict=True)


def _optional_positive(name: str, value: Any) -> float | None:
    return None if value is None else _positive(name, value)


def _force_limit_kind(name: str, value: Any) -> str:
    if value not in FORCE_LIMIT_KINDS:
        raise ConfigError(f"{name} must be one of {FORCE_LIMIT_KINDS}, got {value!r}")
    return value


def _range(name: str, value: Any, *, positive: bool) -> tuple[float, float] | None:
    if value is None:
        return None
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a pair (low, high) of numbers, got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise ConfigError(f"{name} must be finite with low ≤ high, got {value!r}")
    if positive and lo <= 0:
        raise ConfigError(f"{name} are mass factors and must be > 0, got {value!r}")
    return (lo + 0.0, hi + 0.0)  # −0.0 → 0.0: numpy's uniform(0.0, −0.0) says high < low


def _mass_range(name: str, value: Any) -> tuple[float, float] | None:
    return _range(name, value, positive=True)


def _friction_range(name: str, value: Any) -> tuple[float, float] | None:
    return _range(name, value, positive=False)


def _wind(name: str, value: Any) -> tuple[float, ...] | None:
    if value is None:
        return None
    try:
        w = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        w = np.zeros(0)
    if w.ndim != 1 or w.size not in (2, 3) or not np.all(np.isfinite(w)):
        raise ConfigError(f"{name} must be 2 or 3 finite numbers (a force in N), got {value!r}")
    return tuple(float(x) for x in w) if np.any(w != 0) else None


def _delay_steps(name: str, value: Any) -> int:
    k = value
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or not 0 <= k <= MAX_DELAY_STEPS:
        raise ConfigError(
            f"{name} must be an integer in 0..{MAX_DELAY_STEPS} (control steps), got {k!r}"
        )
    return int(k)


def _failure(name: str, value: Any) -> Failure | None:
    return Failure.parse(value)


@dataclass(frozen=True)
class Failure:
    """One agent fails during each episode.

    Args:
        agent: the failing agent's index, or ``None`` for one drawn uniformly per episode.
        time: failure time t_f in seconds (≥ 0; 0 = from the start), or ``None`` for one drawn
            uniformly in :data:`FAILURE_WINDOW` × the episode duration.
        mode: ``"inert"`` (stays an agent whose actions are ignored) or ``"removed"`` (leaves
            the PettingZoo ``env.agents``; its observation becomes zeros; no longer an obstacle
            in ``min_distance``). In both modes its body moves on ballistically.
    """

    agent: int | None = None
    time: float | None = None
    mode: str = "inert"

    def __post_init__(self) -> None:
        if self.agent is not None and (
            isinstance(self.agent, bool)
            or not isinstance(self.agent, int | np.integer)
            or self.agent < 0
        ):
            raise ConfigError(
                f"failure agent must be an agent index ≥ 0 or None, got {self.agent!r}"
            )
        if self.agent is not None:
            object.__setattr__(self, "agent", int(self.agent))
        if self.time is not None:
            object.__setattr__(self, "time", _number("failure time", self.time))
        if self.mode not in FAILURE_MODES:
            raise ConfigError(f"failure mode must be one of {FAILURE_MODES}, got {self.mode!r}")

    @classmethod
    def parse(cls, value: Failure | Mapping[str, Any] | None) -> Failure | None:
        """A :class:`Failure` from itself, ``None``, or a dict with keys agent/time/mode."""
        if value is None or isinstance(value, Failure):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(
                f"failure must be None, a Failure or a dict(agent=, time=, mode=), got {value!r}"
            )
        unknown = set(value) - {f.name for f in fields(cls)}
        if unknown:
            keys = sorted(unknown)
            hint = did_you_mean(keys[0], ("agent", "time", "mode"))
            raise UnknownNameError(f"unknown failure keys {keys}{hint}; allowed: agent, time, mode")
        return cls(**value)


# --------------------------------------------------------------------------------------------
# The table: every condition field is declared here, once
# --------------------------------------------------------------------------------------------


def _option(default: Any, doc: str, check: Callable[[str, Any], Any]) -> Any:
    """A :class:`Conditions` field: its default ("off"), its documentation and its validator
    ``check(name, value)`` (the normalised value, or a ConfigError naming the option)."""
    return field(default=default, metadata={"doc": doc, "check": check})


@dataclass(frozen=True)
class Conditions:
    """Realistic conditions of an env, all off by default (see the module docstring).

    Each field's documentation and validator are in its metadata (``doc``, ``check``);
    :data:`CONDITION_TABLE` lists them, and the env keywords and their help are derived
    from it.
    """

    force_limit: float | None = _option(
        None,
        "actuator bound L (N), or None (off); the action space becomes [−L, L]^d "
        "(L must not exceed max_force)",
        _optional_positive,
    )
    force_limit_kind: str = _option(
        "norm",
        '"norm" (ũ_i = u_i · min(1, L/|u_i|)) or "box" (ũ_i = clip(u_i, −L, L))',
        _force_limit_kind,
    )
    mass_range: tuple[float, float] | None = _option(
        None,
        "(lo, hi) factors > 0: the plant's m_i = m̄_i · U(lo, hi), per episode and agent",
        _mass_range,
    )
    friction_range: tuple[float, float] | None = _option(
        None,
        "(lo, hi) offsets: the plant's D^r_i = D̄^r_i + U(lo, hi), per episode and agent (≥ 0)",
        _friction_range,
    )
    obs_noise_std: float = _option(
        0.0,
        "σ ≥ 0 of the Gaussian noise on every relative measurement and the own ξ_i (m, m/s)",
        _nonnegative,
    )
    wind: tuple[float, ...] | None = _option(
        None,
        "constant force (N) on every agent, d numbers (a 2-vector in 3-D is horizontal)",
        _wind,
    )
    gust_std: float = _option(
        0.0, "stationary std σ ≥ 0 (N) of each agent's Ornstein–Uhlenbeck gust force", _nonnegative
    )
    gust_tau: float = _option(1.0, "gust correlation time τ > 0 (s)", _positive)
    delay_steps: int = _option(
        0,
        f"k, age in control steps of the relative measurements (0 ≤ k < max_steps, "
        f"k ≤ {MAX_DELAY_STEPS})",
        _delay_steps,
    )
    failure: Failure | None = _option(
        None,
        'None, a Failure or dict(agent=, time=, mode="inert" | "removed"): one agent stops '
        "applying force and its constraints drop out",
        _failure,
    )

    def __post_init__(self) -> None:
        for f in fields(self):
            check = f.metadata["check"]
            object.__setattr__(self, f.name, check(f.name, getattr(self, f.name)))

    # ---------------------------------------------------------------- which options are on
    @property
    def saturates(self) -> bool:
        return self.force_limit is not None

    @property
    def mismatched(self) -> bool:
        return self.mass_range is not None or self.friction_range is not None

    @property
    def noisy(self) -> bool:
        return self.obs_noise_std > 0

    @property
    def disturbed(self) -> bool:
        return self.wind is not None or self.gust_std > 0

    @property
    def delayed(self) -> bool:
        return self.delay_steps > 0

    @property
    def fails(self) -> bool:
        return self.failure is not None

    @property
    def is_nominal(self) -> bool:
        """True when every option is off (the env is exactly the paper's setting)."""
        return not (
            self.saturates
            or self.mismatched
            or self.noisy
            or self.disturbed
            or self.delayed
            or self.fails
        )

    def wind_vector(self, dim: int) -> Array:
        """The wind as a (d,) force; a 2-vector in 3-D is horizontal (z = 0)."""
        w = np.zeros(dim)
        if self.wind is not None:
            if len(self.wind) > dim:
                raise ConfigError(
                    f"wind has {len(self.wind)} components but the agents move in R^{dim}"
                )
            w[: len(self.wind)] = self.wind
        return w

    def describe(self) -> str:
        """One line naming the options that are on (docs tables)."""
        parts = []
        if self.saturates:
            parts.append(f"force_limit={self.force_limit:g} ({self.force_limit_kind})")
        if self.mass_range is not None:
            parts.append(f"mass×U{self.mass_range}")
        if self.friction_range is not None:
            parts.append(f"friction+U{self.friction_range}")
        if self.noisy:
            parts.append(f"obs_noise_std={self.obs_noise_std:g}")
        if self.wind is not None:
            parts.append(f"wind={self.wind}")
        if self.gust_std > 0:
            parts.append(f"gust_std={self.gust_std:g}, gust_tau={self.gust_tau:g}")
        if self.delayed:
            parts.append(f"delay_steps={self.delay_steps}")
        if self.fails:
            f = self.failure
            who = "random agent" if f.agent is None else f"agent {f.agent}"
            lo, hi = FAILURE_WINDOW
            when = f"random t_f ∈ [{lo:g}, {hi:g}]·T" if f.time is None else f"t_f = {f.time:g} s"
            parts.append(f"failure: {who}, {when}, {f.mode}")
        return "; ".join(parts) or "none (the paper's setting)"


@dataclass(frozen=True)
class ConditionField:
    """One realistic-condition option, as :class:`Conditions` declares it: the field and env
    keyword ``name``, its type (as written), its default ("off"), its documentation and its
    validator ``check(name, value)``."""

    name: str
    type: str
    default: Any
    doc: str
    check: Callable[[str, Any], Any]


#: The realistic-condition options, in keyword order, read from :class:`Conditions`' fields.
CONDITION_TABLE: tuple[ConditionField, ...] = tuple(
    ConditionField(f.name, str(f.type), f.default, f.metadata["doc"], f.metadata["check"])
    for f in fields(Conditions)
)

#: The option names, in table order.
CONDITION_FIELDS: tuple[str, ...] = tuple(f.name for f in CONDITION_TABLE)


def conditions_doc(indent: str = "    ", width: int = 96) -> str:
    """The options as a docstring section: one wrapped ``name``: doc (default) item each."""
    items = []
    for f in CONDITION_TABLE:
        text = f"``{f.name}``: {f.doc} (default ``{f.default!r}``)."
        items.append(
            textwrap.fill(
                text, width, initial_indent=indent + "* ", subsequent_indent=indent + "  "
            )
        )
    return "\n".join(items)


Conditions.__doc__ += "\n    Args:\n" + conditions_doc(indent="        ")


#: The fixed benchmark bundles (docs/conditions.md): every comparison uses these.
BENCHMARK_CONDITIONS: dict[str, Conditions] = {
    "nominal": Conditions(),
    "saturated": Conditions(force_limit=2.0, force_limit_kind="norm"),
    "mismatch": Conditions(mass_range=(0.5, 2.0), friction_range=(0.0, 0.2)),
    "noisy": Conditions(obs_noise_std=0.05),
    "windy": Conditions(wind=(0.3, 0.0), gust_std=0.2, gust_tau=1.0),
    "delayed": Conditions(delay_steps=2),
    "failure": Conditions(failure=Failure(agent=None, time=None, mode="inert")),
    "hard": Conditions(
        force_limit=2.0,
        force_limit_kind="norm",
        mass_range=(0.5, 2.0),
        friction_range=(0.0, 0.2),
        obs_noise_std=0.05,
        wind=(0.3, 0.0),
        gust_std=0.2,
        gust_tau=1.0,
        delay_steps=2,
        failure=Failure(agent=None, time=None, mode="inert"),
    ),
}


def _check_names(what: str, names: Any) -> None:
    unknown = sorted(set(names) - set(CONDITION_FIELDS))
    if unknown:
        raise UnknownNameError(
            f"unknown {what} {unknown}{did_you_mean(unknown[0], CONDITION_FIELDS)}; "
            f"allowed: {CONDITION_FIELDS}"
        )


def resolve_conditions(
    conditions: str | Conditions | Mapping[str, Any] | None = None, **overrides: Any
) -> Conditions:
    """The env's :class:`Conditions`: a benchmark name, an instance or a dict of fields, with
    individual keyword overrides (``UNSET`` = keep the bundle's value)."""
    if conditions is None:
        base = Conditions()
    elif isinstance(conditions, str):
        if conditions not in BENCHMARK_CONDITIONS:
            raise unknown_name("conditions", conditions, BENCHMARK_CONDITIONS)
        base = BENCHMARK_CONDITIONS[conditions]
    elif isinstance(conditions, Conditions):
        base = conditions
    elif isinstance(conditions, Mapping):
        _check_names("conditions fields", conditions)
        base = Conditions(**conditions)
    else:
        raise ConfigError(
            "conditions must be None, a benchmark name "
            f"{sorted(BENCHMARK_CONDITIONS)}, a Conditions or a dict, got {conditions!r}"
        )
    _check_names("condition options", overrides)
    given = {k: v for k, v in overrides.items() if v is not UNSET}
    return replace(base, **given) if given else base


def check_conditions(
    cond: Conditions, *, n_agents: int, dim: int, max_steps: int, dt: float, nominal_friction: Array
) -> None:
    """Checks that need the task: agent index, wind length, failure time, friction ≥ 0, delay
    shorter than the episode."""
    cond.wind_vector(dim)
    if (
        cond.friction_range is not None
        and float(np.min(nominal_friction)) + cond.friction_range[0] < 0
    ):
        raise ConfigError(
            f"friction_range {cond.friction_range} would make a plant friction negative "
            f"(nominal friction min {float(np.min(nominal_friction)):g})"
        )
    if cond.delay_steps >= max_steps:
        raise ConfigError(
            f"delay_steps {cond.delay_steps} must be below max_steps {max_steps}: no "
            "measurement of the episode would ever arrive"
        )
    f = cond.failure
    if f is None:
        return
    if f.agent is not None and f.agent >= n_agents:
        raise ConfigError(f"failure agent {f.agent} out of range 0..{n_agents - 1}")
    if f.time is not None and math.ceil(f.time / dt - 1e-9) >= max_steps:
        raise ConfigError(
            f"failure time {f.time:g} s is not before the episode ends "
            f"(max_steps · dt = {max_steps * dt:g} s)"
        )


def bundle_table() -> str:
    """The benchmark bundles as a Markdown table (docs/conditions.md)."""
    rows = ["| conditions= | options |", "|---|---|"]
    rows += [f"| `{name}` | {cond.describe()} |" for name, cond in BENCHMARK_CONDITIONS.items()]
    return "\n".join(rows) + "\n"


if __name__ == "__main__":  # python -m formation_envs.conditions
    print(bundle_table(), end="")

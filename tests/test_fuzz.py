"""Property-based fuzzing of every input: constructor arguments, formations and actions.

The property, for every input hypothesis draws: it either works or raises the package's error
(:class:`formation_envs.errors.FormationError`, a ``ValueError``) whose message names the
argument; nothing non-finite reaches an observation, a reward or an info value; and no
traceback ends inside numpy, scipy or gymnasium.

Profiles: ``ci`` (default; derandomised, ~60 examples per test, well under a minute) and
``slow`` (many more, random): ``HYPOTHESIS_PROFILE=slow pytest tests/test_fuzz.py``.
"""

from __future__ import annotations

import importlib
import inspect
import os
import traceback
import warnings
from typing import Any

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, event, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

import formation_envs  # noqa: E402
from formation_envs import Angle, Bearing, Displacement, Distance, Formation  # noqa: E402
from formation_envs.conditions import BENCHMARK_CONDITIONS, CONDITION_FIELDS  # noqa: E402
from formation_envs.config import make_config  # noqa: E402
from formation_envs.errors import ActionError, ConfigError, FormationError  # noqa: E402
from formation_envs.gym_env import FormationGymEnv  # noqa: E402
from formation_envs.sb3 import SharedPolicyVecEnv  # noqa: E402
from formation_envs.vector import FormationVectorEnv  # noqa: E402

#: A fifth constraint type on another branch; fuzzed as soon as the package exports it.
SignedArea = getattr(formation_envs, "SignedArea", None)

_QUIET = [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much]
settings.register_profile(
    "ci", max_examples=60, derandomize=True, deadline=None, suppress_health_check=_QUIET
)
settings.register_profile("slow", max_examples=600, deadline=None, suppress_health_check=_QUIET)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

PACKAGE_DIR = os.path.dirname(formation_envs.__file__) + os.sep
FORMS = ("parallel", "gym", "vector", "sb3")

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning", "ignore::RuntimeWarning")


# ============================================================================================
# The property's checks
# ============================================================================================


def check_error(exc: BaseException, names: tuple[str, ...] = (), *, strict: bool = True) -> None:
    """``exc`` is the package's error (``strict``) or at least raised inside the package, and
    its message names one of ``names``."""
    frames = traceback.extract_tb(exc.__traceback__)
    where = f"{frames[-1].filename}:{frames[-1].lineno}" if frames else "?"
    own = isinstance(exc, FormationError)
    inside = bool(frames) and frames[-1].filename.startswith(PACKAGE_DIR)
    assert own or (not strict and inside and isinstance(exc, ValueError | TypeError)), (
        f"{type(exc).__name__} raised at {where} is not a FormationError: {exc}"
    )
    event(f"raised {type(exc).__name__}")
    msg = str(exc)
    assert msg, f"{type(exc).__name__} without a message at {where}"
    if names:
        assert any(n in msg for n in names), f"message names none of {sorted(names)}: {msg}"


#: Info keys that are a minimum over agent pairs: +inf when no pair is left (after a failure).
EMPTY_MINIMA = ("min_distance", "min_constraint_distance")


def assert_finite(value: Any, what: str) -> None:
    """Every number in ``value`` (arrays, dicts, lists, object arrays) is finite."""
    if isinstance(value, dict):
        for k, v in value.items():
            assert_finite(v, f"{what}[{k!r}]")
    elif isinstance(value, list | tuple):
        for k, v in enumerate(value):
            assert_finite(v, f"{what}[{k}]")
    elif isinstance(value, np.ndarray) and value.dtype == object:
        for k, v in enumerate(value.reshape(-1)):
            if v is not None:
                assert_finite(v, f"{what}[{k}]")
    elif isinstance(value, np.ndarray | float | np.floating):
        arr = np.asarray(value)
        if arr.dtype.kind in "fc":
            if any(what.endswith(f"[{k!r}]") for k in EMPTY_MINIMA):
                arr = arr[arr != np.inf]  # the documented "no such pair"
            assert np.all(np.isfinite(arr)), f"{what} is not finite: {value}"


# ============================================================================================
# Environments of every form, driven the same way
# ============================================================================================


def build(form: str, task: str, kwargs: dict[str, Any]):
    if form == "parallel":
        mod = importlib.import_module(formation_envs.TASK_MODULES[task])
        return mod.parallel_env(**kwargs)
    if form == "gym":
        return FormationGymEnv(task, **kwargs)
    if form == "vector":
        return FormationVectorEnv(task, 2, **kwargs)
    return SharedPolicyVecEnv(task, 2, **kwargs)


def reset(form: str, env, seed: int):
    if form == "parallel":
        obs, infos = env.reset(seed=seed)
        return obs, infos
    if form in ("gym", "vector"):
        return env.reset(seed=seed)
    env.seed(seed)
    return env.reset(), env.reset_infos


def action_shape(form: str, env) -> tuple[int, ...]:
    cfg = env.config
    n, d = cfg.n_agents, cfg.dim
    return {
        "parallel": (n, d),
        "gym": (n * d,),
        "vector": (2, n * d),
        "sb3": (2 * n, d),
    }[form]


def step(form: str, env, action):
    """One step; ``action`` is an array of :func:`action_shape` (a dict for the parallel form
    is built from its rows, or passed as is if it is not an array)."""
    if form == "parallel":
        if isinstance(action, np.ndarray) and action.shape[:1] == (len(env.possible_agents),):
            action = {a: action[env.agent_index[a]] for a in env.agents}
        obs, rewards, terms, truncs, infos = env.step(action)
        return obs, rewards, infos
    if form == "sb3":
        obs, rewards, _, infos = env.step(action)
        return obs, rewards, infos
    obs, rewards, _, _, infos = env.step(action)
    return obs, rewards, infos


def done(form: str, env) -> bool:
    return form == "parallel" and not env.agents


def exercise(form: str, env, seed: int, steps: int = 3) -> None:
    """Reset and step with in-bounds random forces: everything returned is finite."""
    try:
        obs, infos = reset(form, env, seed)
    except FormationError as exc:
        # known limit: make_config checks one random start (seed 0); for a formation whose
        # unconstrained agents sit close together, other seeds may find none
        check_error(exc, ("collision_radius",))
        return
    event("worked")
    assert_finite(obs, "reset observation")
    assert_finite(infos, "reset info")
    rng = np.random.default_rng(seed)
    bound = float(env.config.max_force)
    for _ in range(steps):
        if done(form, env):
            break
        action = rng.uniform(-bound, bound, action_shape(form, env)).astype(np.float32)
        action = np.clip(action, -bound, bound)  # float32 rounding must not leave the box
        obs, rewards, infos = step(form, env, action)
        assert_finite(obs, "observation")
        assert_finite(rewards, "reward")
        assert_finite(infos, "info")


# ============================================================================================
# Strategies
# ============================================================================================

wild_floats = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 5e-324, 1e-300, 1e-9, 1e10, 1e20, 1e40, 1e300, -1e300]),
)
#: Anything a user might pass by mistake.
wild = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**30), 10**30),
    wild_floats,
    st.text(max_size=4),
    st.sampled_from(["1.5", "nan", "paper", "norm"]),
    st.complex_numbers(max_magnitude=10),
    st.lists(wild_floats, max_size=4),
    st.dictionaries(st.text(max_size=3), st.integers(0, 3), max_size=2),
)


def vectors(shape, lo: float = -10.0, hi: float = 10.0):
    return hnp.arrays(np.float64, shape, elements=st.floats(lo, hi))


def scaled(shape):
    """Sensible numbers times 10^k, k up to 120: crosses every magnitude bound."""
    return st.tuples(vectors(shape, -3, 3), st.integers(0, 120)).map(lambda t: t[0] * 10.0 ** t[1])


def positive(lo: float, hi: float):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def condition_value(name: str, n: int, d: int):
    """Plausible values of one condition option (the wild ones are added by the caller)."""
    return {
        "force_limit": st.one_of(st.none(), positive(0.1, 200.0)),
        "force_limit_kind": st.sampled_from(["norm", "box", "clip"]),
        "mass_range": st.one_of(
            st.none(),
            st.tuples(positive(0.1, 1.0), positive(1.0, 3.0)),
            st.tuples(positive(1e-300, 1.0), positive(1.0, 1e300)),
        ),
        "friction_range": st.one_of(
            st.none(), st.tuples(positive(0.0, 0.5), positive(0.5, 1.0)), st.just((-1.0, 1e20))
        ),
        "obs_noise_std": st.one_of(positive(0.0, 0.5), st.just(1e30)),
        "wind": st.one_of(st.none(), vectors((d,), -2, 2), scaled((d,)), vectors((5,))),
        "gust_std": st.one_of(positive(0.0, 1.0), st.just(1e200)),
        "gust_tau": positive(1e-3, 10.0),
        "delay_steps": st.integers(-1, 12),
        "failure": st.one_of(
            st.none(),
            st.fixed_dictionaries(
                {},
                optional={
                    "agent": st.integers(-1, n),
                    "time": st.one_of(positive(0.0, 3.0), st.just(1e9)),
                    "mode": st.sampled_from(["inert", "removed", "gone"]),
                },
            ),
        ),
    }[name]


def keyword_value(name: str, task: str, n: int, d: int, ref: np.ndarray):
    """Plausible values of one constructor keyword."""
    if name in CONDITION_FIELDS:
        return condition_value(name, n, d)
    presets = sorted(formation_envs.TASKS[task].presets)
    near = vectors((n, d), -0.05, 0.05).map(lambda e: ref + e)
    return {
        "preset": st.one_of(st.none(), st.sampled_from(presets), st.text(max_size=6)),
        "formation": st.one_of(
            st.none(),
            st.sampled_from(
                [ex.formation for t in formation_envs.TASKS.values() for ex in t.presets.values()]
            ),
        ),
        "n_agents": st.one_of(st.none(), st.integers(-1, 9), st.sampled_from([4.0, "6", True])),
        "dim": st.one_of(st.none(), st.integers(0, 4), st.sampled_from([2.0, "3"])),
        "initial_positions": st.one_of(
            st.none(), near, near.map(lambda q: q * 1e100), scaled((n, d)), vectors((n + 1, d))
        ),
        "target_velocity": st.one_of(st.none(), vectors((d,)), scaled((d,)), vectors((d + 1,))),
        "masses": st.one_of(
            st.none(), positive(1e-3, 1e3), positive(1e-3, 1e3).map(lambda m: [m] * n), scaled((n,))
        ),
        "friction": st.one_of(st.none(), positive(0.0, 5.0), scaled((n,)), st.just(-1.0)),
        "dt": st.one_of(positive(1e-3, 0.2), st.sampled_from([1e-12, 10.0, 1e10, 1e300])),
        "max_steps": st.one_of(st.none(), st.integers(1, 40), st.integers(-5, 10**12)),
        "max_cycles": st.one_of(st.none(), st.integers(1, 40), st.integers(-5, 10**12)),
        "normalize_actions": st.one_of(st.booleans(), st.sampled_from([0, 1, "yes", None])),
        "collision_radius": st.one_of(positive(1e-4, 0.2), st.sampled_from([0.0, 1.0, 1e9])),
        "max_force": st.one_of(positive(0.1, 1e3), st.sampled_from([1e-30, 1e38, 3.5e38, 1e300])),
        "start_noise": st.one_of(positive(0.0, 1.0), st.sampled_from([50.0, 1e10, 1e300])),
        "effort_weight": st.one_of(positive(0.0, 1.0), st.sampled_from([1e10, 1e300])),
        "allow_flexible": st.booleans(),
        "reward": st.sampled_from(["cost", "log", "log", "lgo", None, 1]),
        "reward_scale": st.one_of(
            st.none(), positive(1e-3, 1e3), st.sampled_from([0.0, -1.0, 1e300, "1"])
        ),
        "divergence_cost": st.one_of(
            st.none(), positive(1.0, 1e6), st.sampled_from([0.0, float("inf"), 1e300])
        ),
        "conditions": st.one_of(
            st.none(),
            st.sampled_from(sorted(BENCHMARK_CONDITIONS)),
            st.text(max_size=6),
            st.dictionaries(
                st.sampled_from(["force_limit", "obs_noise_std", "delay_steps", "gust_std"]),
                st.floats(0.0, 3.0),
                max_size=2,
            ),
        ),
        "render_mode": st.sampled_from([None, "rgb_array", "ansi"]),
        "collisions": st.sampled_from(["constrained", "any", "all", None]),
        "neighbours": st.one_of(st.integers(-1, n), st.sampled_from([1.0, "2", True])),
        "sensing_radius": st.one_of(
            positive(1e-3, 5.0), st.sampled_from([0.0, -1.0, float("inf"), float("nan"), "1"])
        ),
    }[name]


#: Every constructor keyword: make_config's (condition options included) and render_mode.
KEYWORDS: tuple[str, ...] = (
    *(p for p in inspect.signature(make_config).parameters if p != "task_name"),
    "render_mode",
)


def test_every_constructor_keyword_has_a_strategy():
    ref = np.zeros((4, 2))
    for name in KEYWORDS:
        assert keyword_value(name, "distance", 4, 2, ref) is not None
    assert set(CONDITION_FIELDS) <= set(KEYWORDS)


# ============================================================================================
# Constructor arguments
# ============================================================================================


@st.composite
def constructor_cases(draw):
    task = draw(st.sampled_from(sorted(formation_envs.TASKS)))
    t = formation_envs.TASKS[task]
    example = t.presets[t.default_preset]
    n, d = example.formation.n_agents, example.formation.dim
    ref = np.asarray(example.initial_positions, dtype=float)
    names = draw(st.sets(st.sampled_from(KEYWORDS), max_size=4))
    kwargs = {}
    for name in sorted(names):  # sorted: reproducible draws (sets have no order)
        plausible = keyword_value(name, task, n, d, ref)
        kwargs[name] = draw(st.one_of(plausible, plausible, wild))
    if "formation" not in kwargs and draw(st.booleans()):
        kwargs.setdefault("preset", t.default_preset)
    return draw(st.sampled_from(FORMS)), task, kwargs


@given(case=constructor_cases(), seed=st.integers(0, 2**16))
def test_constructor_arguments_work_or_raise_a_named_error(case, seed):
    form, task, kwargs = case
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            env = build(form, task, kwargs)
        except Exception as exc:  # noqa: BLE001 - the property is about which exception
            fields = kwargs.get("conditions")  # a dict's fields are named by their own names
            fields = tuple(fields) if isinstance(fields, dict) else ()
            check_error(exc, (*kwargs, *fields, task))
            return
        exercise(form, env, seed)


# ============================================================================================
# Formations: every constraint type, random targets, indices and dimensions
# ============================================================================================


@st.composite
def constraint_specs(draw, n: int, d: int, with_targets: bool, clean: bool):
    """A list of constraints over agents 0..n−1: ``clean``, distinct in-range members and no
    repeated constraint; else indices sometimes out of range, repeated or equal."""
    distinct = st.lists(st.integers(0, n - 1), min_size=3, max_size=3, unique=True)
    anything = st.lists(st.integers(-1, n + 1), min_size=3, max_size=3)
    kinds = ["displacement", "distance", "bearing"]
    if d == 2 or not clean:
        kinds.append("angle")
    if SignedArea is not None and (d == 2 or not clean):
        kinds.append("signed_area")
    out, seen = [], set()
    for _ in range(draw(st.integers(1, 2 * n))):
        kind = draw(st.sampled_from(kinds))
        if n < 3 and kind in ("angle", "signed_area") and clean:
            continue
        if clean or draw(st.integers(0, 3)):
            i, j, k = draw(distinct) if n >= 3 else (*draw(st.permutations(range(n))), 0)
        else:
            i, j, k = draw(anything)
        key = (kind, frozenset((i, j, k) if kind in ("angle", "signed_area") else (i, j)))
        if clean and key in seen:
            continue
        seen.add(key)
        if kind == "displacement":
            target = tuple(draw(vectors((d,)))) if with_targets else None
            out.append(Displacement(i, j, target))
        elif kind == "distance":
            target = draw(st.one_of(positive(0.1, 5.0), wild_floats)) if with_targets else None
            out.append(Distance(i, j, target))
        elif kind == "bearing":
            if with_targets:
                v = draw(vectors((d,)))
                unit = draw(st.booleans()) and np.linalg.norm(v) > 1e-3
                target = tuple(v / np.linalg.norm(v)) if unit else tuple(v)
            else:
                target = None
            out.append(Bearing(i, j, target))
        elif kind == "angle":
            target = draw(st.one_of(positive(0.1, 3.0), wild_floats)) if with_targets else None
            out.append(Angle(i, j, k, target))
        else:
            target = draw(st.one_of(positive(-2.0, 2.0), wild_floats)) if with_targets else None
            out.append(SignedArea(i, j, k, target))
    return out


@st.composite
def formations(draw):
    n = draw(st.integers(2, 6))
    d = draw(st.sampled_from([2, 3]))
    clean = draw(st.integers(0, 3)) > 0  # mostly specs that can be valid
    if draw(st.integers(0, 3)) > 0:  # from a shape: consistent targets
        shape = draw(st.one_of(vectors((n, d), -3, 3), vectors((n, d), -3, 3), scaled((n, d))))
        specs = draw(constraint_specs(n, d, with_targets=False, clean=clean))
        return "from_shape", (shape, specs)
    return "targets", (n, d, draw(constraint_specs(n, d, with_targets=True, clean=clean)))


def make_formation(how: str, args) -> Formation:
    if how == "from_shape":
        return Formation.from_shape(*args)
    return Formation(*args)


FAILURES = [
    None,
    None,
    "hard",
    {"failure": {"agent": 0, "time": 0.0, "mode": "removed"}},
    {"failure": {"agent": 1, "time": 0.05, "mode": "inert"}, "obs_noise_std": 0.1},
]


@given(
    spec=formations(),
    seed=st.integers(0, 2**16),
    form=st.sampled_from(FORMS),
    conditions=st.sampled_from(FAILURES),
)
def test_random_formations_work_or_raise_a_named_error(spec, seed, form, conditions):
    how, args = spec
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            formation = make_formation(how, args)
        except Exception as exc:  # noqa: BLE001
            # Formation's own errors are ValueError/TypeError raised by formation_envs itself
            check_error(exc, strict=False)
            return
        kinds = set(formation.kinds)
        fits = [t for t, task in formation_envs.TASKS.items() if kinds <= set(task.kinds)]
        task = fits[0] if fits else "distance"
        kwargs = {"formation": formation, "allow_flexible": True, "max_steps": 5}
        kwargs["conditions"] = conditions
        try:
            env = build(form, task, kwargs)
        except Exception as exc:  # noqa: BLE001
            check_error(exc, ("formation", "collision_radius", "start_noise", "delay_steps"))
            return
        exercise(form, env, seed)


# ============================================================================================
# Actions: shapes, dtypes, values
# ============================================================================================

_ENVS: dict[tuple[str, str], Any] = {}


def ready_env(form: str, conditions: str | None):
    """One env per (form, conditions), reset; reused across examples (cheap)."""
    key = (form, conditions or "nominal")
    env = _ENVS.get(key)
    if env is None or done(form, env):
        env = build(form, "distance", {"preset": "paper", "conditions": conditions})
        reset(form, env, 0)
        _ENVS[key] = env
    return env


DTYPES = [np.float64, np.float32, np.float16, np.int64, np.int8, np.uint8, np.bool_, np.complex128]


@st.composite
def actions(draw, shape: tuple[int, ...], bound: float):
    """An action for an env whose action array has ``shape``: mostly right-shaped arrays of
    every dtype with in-bound, NaN, inf, huge values; sometimes anything."""
    kind = draw(st.sampled_from(["array", "array", "array", "list", "wrong_shape", "wild"]))
    if kind == "wild":
        return draw(st.one_of(wild, st.just("1"), st.just([["1", "2"]])))
    if kind == "wrong_shape":
        dims = st.integers(0, 5)
        return np.zeros(draw(st.lists(dims, min_size=0, max_size=3).map(tuple)))
    arr = draw(hnp.arrays(np.float64, shape, elements=positive(-bound, bound)))
    if draw(st.booleans()):  # one entry NaN, inf or beyond the bound
        bad = st.sampled_from([np.nan, np.inf, -np.inf, 1e300, bound * 1.01])
        arr.reshape(-1)[draw(st.integers(0, arr.size - 1))] = draw(bad)
    dtype = draw(st.sampled_from(DTYPES))
    with np.errstate(all="ignore"):
        if dtype is np.complex128:
            arr = arr + 1j * draw(st.sampled_from([0.0, 1.0]))
        else:
            arr = arr.astype(dtype)
    if kind == "list":  # nested Python lists, sometimes with a foreign element
        out = arr.tolist()
        if draw(st.booleans()):
            row = out[draw(st.integers(0, len(out) - 1))]
            bad = draw(st.sampled_from([None, "x", "1.0", [1.0, 2.0], 1 + 2j]))
            if isinstance(row, list):
                row[0] = bad
            else:
                out[0] = bad
        return out
    return arr


@given(
    data=st.data(),
    form=st.sampled_from(FORMS),
    conditions=st.sampled_from([None, "saturated", "hard"]),
)
def test_actions_work_or_raise_a_named_error(data, form, conditions):
    env = ready_env(form, conditions)
    action = data.draw(actions(action_shape(form, env), float(env.config.max_force)))
    q_before = env.unwrapped.positions if form == "parallel" else env.positions
    try:
        obs, rewards, infos = step(form, env, action)
    except Exception as exc:  # noqa: BLE001
        check_error(exc, ("action", "agent_"))
        assert isinstance(exc, ActionError)
        q_after = env.unwrapped.positions if form == "parallel" else env.positions
        np.testing.assert_array_equal(q_after, q_before)  # a rejected action moves nothing
        return
    event("worked")
    assert_finite(obs, "observation")
    assert_finite(rewards, "reward")
    assert_finite(infos, "info")


@given(
    data=st.data(),
    agent=st.integers(0, 3),
    bad=st.sampled_from([None, "x", "1.5", 1 + 1j, [1.0], [1.0, 2.0, 3.0], [[0.0, 0.0]], np.nan]),
)
def test_a_bad_parallel_action_names_its_agent(data, agent, bad):
    env = ready_env("parallel", None)
    action = {a: np.zeros(2) for a in env.agents}
    action[f"agent_{agent}"] = (
        np.array([bad, 0.0], dtype=object) if data.draw(st.booleans()) else bad
    )
    with pytest.raises(ActionError, match=f"agent_{agent}"):
        env.step(action)


# ============================================================================================
# Seeds (issue 27, item 9): integers in [0, 2**32) everywhere, else a ConfigError naming seed
# ============================================================================================

#: Seeds a user might pass: valid ones (edges, numpy types) among everything else.
seeds = st.one_of(
    st.integers(-(2**33), 2**33),
    st.sampled_from([0, 2**32 - 1, 2**32, -1, 10**30]),
    st.integers(0, 2**32 - 1).map(np.uint32),
    st.integers(-(2**40), 2**40).map(np.int64),
    wild,
)


def valid_seed(seed: Any) -> bool:
    """The documented rule (formation_envs.seeding), restated independently."""
    return (
        isinstance(seed, int | np.integer) and not isinstance(seed, bool) and 0 <= int(seed) < 2**32
    )


@given(seed=seeds, form=st.sampled_from(FORMS))
def test_a_seed_works_or_raises_a_config_error_naming_it(seed, form):
    env = ready_env(form, None)
    try:
        obs, infos = reset(form, env, seed)
    except Exception as exc:  # noqa: BLE001
        check_error(exc, ("seed",))
        assert isinstance(exc, ConfigError) and not valid_seed(seed), exc
        return
    assert valid_seed(seed) or seed is None, f"seed {seed!r} was accepted"
    event("worked")
    assert_finite(obs, "reset observation")

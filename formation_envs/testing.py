"""Env checks for your own formations, presets, conditions and wrappers, in one call.

:func:`check_formation_env` runs the libraries' conformance checks (PettingZoo, gymnasium,
stable-baselines3) and this suite's physics checks on one configured env, and reports every
failed check by name. In a pytest file, one line per env::

    from formation_envs.testing import parametrize_envs

    test_my_envs = parametrize_envs({"triangle": lambda: distance_v0.parallel_env(formation=f)})

The gymnasium view, the vector forms and the Jacobian checks are built from the env's
``env.unwrapped.config`` (:class:`~formation_envs.config.EnvConfig`); the PettingZoo,
determinism, locality, H^cl and plant checks run on your env itself (wrappers included).
A wrapper that changes observations or rewards is not part of that config, so the vector forms
do not reproduce it: skip that check by name, ``check_formation_env(...,
skip={"vector_matches_single"})``.
"""

from __future__ import annotations

import contextlib
import copy
import importlib.util
import io
import traceback
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from formation_envs.config import EnvConfig
from formation_envs.errors import EnvCheckWarning  # noqa: F401 (re-exported)
from formation_envs.seeding import check_seed, copy_seed

Array = np.ndarray
EnvFactory = Callable[[], Any]

#: Warnings the library checkers raise about this suite's deliberate choices (unbounded
#: physical observations, forces in newtons, PettingZoo's arbitrary reset options).
KNOWN_WARNINGS: tuple[str, ...] = (
    r".*observation space (minimum|maximum) value is (-)?infinity",
    r".*(minimum|maximum) observation space value is (-)?infinity",
    r".*(minimum|maximum) state space value is (-)?infinity",
    r".*symmetric and normalized",
    r"ignoring unknown reset options",
)


class EnvCheckError(AssertionError):
    """One or more checks of :func:`check_formation_env` failed; ``.report`` has them all."""

    def __init__(self, report: EnvCheckReport) -> None:
        super().__init__(str(report))
        self.report = report


@dataclass(frozen=True)
class CheckResult:
    """The outcome of one named check."""

    name: str
    status: Literal["passed", "failed", "skipped"]
    message: str = ""


@dataclass
class EnvCheckReport:
    """All check results of one env; ``ok`` when none failed."""

    label: str
    results: list[CheckResult] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures

    @property
    def failures(self) -> list[CheckResult]:
        return [r for r in self.results if r.status == "failed"]

    @property
    def skipped(self) -> list[CheckResult]:
        return [r for r in self.results if r.status == "skipped"]

    def raise_on_failure(self) -> None:
        """Raise :class:`EnvCheckError` naming every failed check."""
        if not self.ok:
            raise EnvCheckError(self)

    def __str__(self) -> str:
        passed = sum(r.status == "passed" for r in self.results)
        head = (
            f"{self.label}: {len(self.failures)} of {len(self.results)} checks failed "
            f"({passed} passed, {len(self.skipped)} skipped)"
        )
        lines = [head]
        lines += [f"  FAILED {r.name}: {r.message}" for r in self.failures]
        lines += [f"  skipped {r.name}: {r.message}" for r in self.skipped]
        return "\n".join(lines)


class _Skip(Exception):
    """Raised inside a check that does not apply to this env (the message says why)."""


# ============================================================================ env plumbing
@dataclass
class _Subject:
    """The env under test: how to build it, its config and the seeds/steps to use."""

    factory: EnvFactory
    config: EnvConfig
    seeds: tuple[int, ...]
    steps: int

    @property
    def task(self) -> str:
        return self.config.task.name

    def kwargs(self) -> dict[str, Any]:
        return config_kwargs(self.config)


def config_kwargs(config: EnvConfig) -> dict[str, Any]:
    """Keyword arguments that rebuild ``config`` with ``make_config(task, **kwargs)``."""
    kw: dict[str, Any] = {
        "target_velocity": config.target_velocity,
        "masses": config.masses,
        "friction": config.friction,
        "dt": config.dt,
        "max_steps": config.max_steps,
        "collision_radius": config.collision_radius,
        "max_force": config.max_force,
        "start_noise": config.start_noise,
        "effort_weight": config.effort_weight,
        "conditions": config.conditions,
        "normalize_actions": config.normalize_actions,
        "collisions": config.collisions,
        "neighbours": config.neighbours,
        "sensing_radius": config.sensing_radius,
    }
    if config.reward != "cost":
        kw["reward"] = config.reward
        kw["reward_scale"] = config.reward_scale
        kw["divergence_cost"] = config.divergence_cost
    if config.preset is not None:
        kw["preset"] = config.preset
    else:
        kw["formation"] = config.formation
        if not config.formation.rigidity().is_rigid:
            kw["allow_flexible"] = True
    if config.initial_positions is not None:
        kw["initial_positions"] = config.initial_positions
    return kw


def _config_of(env: Any, what: str) -> EnvConfig:
    base = getattr(env, "unwrapped", env)
    config = getattr(base, "config", None)
    if not isinstance(config, EnvConfig):
        raise TypeError(
            f"{what} must be a formation_envs PettingZoo env (or a wrapper around one) with "
            f"env.unwrapped.config an EnvConfig; got {type(env).__name__}"
        )
    return config


def _subject(env_or_factory: Any, seeds: Any, steps: Any) -> _Subject:
    if isinstance(seeds, int | np.integer):
        seeds = (seeds,)
    seeds = tuple(seeds) if isinstance(seeds, Iterable) and not isinstance(seeds, str) else ()
    if not seeds:
        raise ValueError("seeds must be one or more seeds (integers in [0, 2**32))")
    seeds = tuple(check_seed(s, f"seeds[{k}]", optional=False) for k, s in enumerate(seeds))
    if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    if hasattr(env_or_factory, "possible_agents"):  # an env instance: copies of it, pristine
        pristine = copy.deepcopy(env_or_factory)

        def factory() -> Any:
            return copy.deepcopy(pristine)

        config = _config_of(env_or_factory, "env_or_factory")
    elif callable(env_or_factory):
        factory = env_or_factory
        config = _config_of(factory(), "env_or_factory() (the factory's env)")
    else:
        raise TypeError(
            "env_or_factory must be a PettingZoo ParallelEnv or a callable () -> ParallelEnv, "
            f"got {type(env_or_factory).__name__}"
        )
    return _Subject(factory, config, seeds, int(steps))


def _random_actions(env: Any, rng: np.random.Generator, scale: float = 0.2) -> dict[str, Array]:
    """Forces within ``scale`` of each live agent's bounds (small: no episode ends early)."""
    out = {}
    for a in env.agents:
        space = env.action_space(a)
        out[a] = (scale * rng.uniform(space.low, space.high)).astype(np.float32)
    return out


def _stacked(obs: Mapping[str, Array], agents: Sequence[str], size: int) -> Array:
    """Observations in agent order; a removed agent's row is zeros (as in the vector forms)."""
    zero = np.zeros(size, dtype=np.float32)
    return np.stack([np.asarray(obs.get(a, zero)) for a in agents])


def _length_scale(config: EnvConfig) -> float:
    ref = config.formation.reference_positions
    i, j = config.formation.sensing_pairs.T
    return float(np.mean(np.linalg.norm(ref[j] - ref[i], axis=1)))


# ============================================================================ library checks
def check_pettingzoo_parallel_api(s: _Subject) -> None:
    """PettingZoo's ``parallel_api_test`` on the env."""
    from pettingzoo.test import parallel_api_test

    parallel_api_test(s.factory(), num_cycles=s.steps)


def check_pettingzoo_seed(s: _Subject) -> None:
    """PettingZoo's ``parallel_seed_test``: two builds with one seed give the same episode."""
    from pettingzoo.test import parallel_seed_test

    parallel_seed_test(s.factory, num_cycles=s.steps)


def check_pettingzoo_state(s: _Subject) -> None:
    """PettingZoo's ``state_test`` (the global ``state()`` for centralised critics)."""
    from pettingzoo.test import state_test
    from pettingzoo.utils.conversions import parallel_to_aec

    env = s.factory()
    if not hasattr(env, "state"):
        raise _Skip("the env has no state()")
    state_test(parallel_to_aec(s.factory()), env, num_cycles=s.steps)


def _gym_env(s: _Subject):
    from formation_envs.gym_env import FormationGymEnv

    return FormationGymEnv(s.task, **s.kwargs())


def check_gymnasium_check_env(s: _Subject) -> None:
    """gymnasium's ``check_env`` on the centralised view built with the env's configuration."""
    from gymnasium.utils.env_checker import check_env

    check_env(_gym_env(s), skip_render_check=True)


def _require_sb3() -> None:
    if importlib.util.find_spec("stable_baselines3") is None:
        raise _Skip("stable-baselines3 is not installed (pip install 'formation-envs[rl]')")


def check_sb3_check_env(s: _Subject) -> None:
    """stable-baselines3's ``check_env`` on the centralised gymnasium view."""
    _require_sb3()
    from stable_baselines3.common.env_checker import check_env

    check_env(_gym_env(s), warn=False, skip_render_check=True)


def check_sb3_vecenv(s: _Subject) -> None:
    """:class:`~formation_envs.vector.SharedPolicyVecEnv` sanity: shapes, dtypes, spaces,
    one info dict per sub-environment, finite rewards."""
    _require_sb3()
    from formation_envs.sb3 import SharedPolicyVecEnv

    venv = SharedPolicyVecEnv(s.task, 2, seed=s.seeds[0], **s.kwargs())
    k = venv.num_envs
    obs = venv.reset()
    _expect(obs.shape == (k, *venv.observation_space.shape), f"reset obs shape {obs.shape}")
    _expect(obs.dtype == np.float32, f"reset obs dtype {obs.dtype}, expected float32")
    rng = np.random.default_rng(s.seeds[0])
    low, high = venv.action_space.low, venv.action_space.high
    for t in range(s.steps):
        act = (0.2 * rng.uniform(low, high, size=(k, *low.shape))).astype(np.float32)
        obs, rewards, dones, infos = venv.step(act)
        _expect(obs.shape == (k, *venv.observation_space.shape), f"step {t}: obs {obs.shape}")
        _expect(all(venv.observation_space.contains(o) for o in obs), f"step {t}: obs off-space")
        _expect(rewards.shape == (k,) and np.all(np.isfinite(rewards)), f"step {t}: rewards")
        _expect(dones.shape == (k,) and dones.dtype == bool, f"step {t}: dones {dones.dtype}")
        _expect(len(infos) == k and all(isinstance(i, dict) for i in infos), f"step {t}: infos")
        for j in np.flatnonzero(dones).tolist():
            _expect("terminal_observation" in infos[j], f"step {t}: no terminal_observation")


def _expect(ok: bool, message: str) -> None:
    if not ok:
        raise AssertionError(message)


# ============================================================================ consistency checks
def _rollout(env: Any, seed: int, steps: int, action_seed: int) -> list:
    rng = np.random.default_rng(action_seed)
    traj = [env.reset(seed=seed)]
    for _ in range(steps):
        if not env.agents:
            traj.append(env.reset())
        traj.append(env.step(_random_actions(env, rng)))
    return traj


def check_determinism(s: _Subject) -> None:
    """Two builds reset with the same seed and given the same forces step identically."""
    from gymnasium.utils.env_checker import data_equivalence

    for seed in s.seeds:
        a = _rollout(s.factory(), seed, s.steps, seed)
        b = _rollout(s.factory(), seed, s.steps, seed)
        for t, (xa, xb) in enumerate(zip(a, b, strict=True)):
            if not data_equivalence(xa, xb):
                raise AssertionError(
                    f"seed {seed}: two builds differ at step {t} (an RNG not seeded by reset?)"
                )


def check_vector_matches_single(s: _Subject) -> None:
    """Copy c of each vector form equals the env reset with ``seed + c`` (same forces)."""
    from formation_envs.sb3 import SharedPolicyVecEnv
    from formation_envs.vector import FormationVectorEnv

    sb3 = importlib.util.find_spec("stable_baselines3") is not None
    forms = {"FormationVectorEnv": FormationVectorEnv}
    if sb3:
        forms["SharedPolicyVecEnv"] = SharedPolicyVecEnv
    b, seed = 2, s.seeds[0]
    for name, cls in forms.items():
        venv = cls(s.task, b, seed=seed, **s.kwargs())
        singles = [s.factory() for _ in range(b)]
        agents = list(singles[0].possible_agents)
        n, d, size = len(agents), s.config.dim, venv.layout.size
        single_obs = [e.reset(seed=copy_seed(seed, c))[0] for c, e in enumerate(singles)]
        obs = venv.reset() if name == "SharedPolicyVecEnv" else venv.reset(seed=seed)[0]
        rng = np.random.default_rng(seed)
        for t in range(s.steps + 1):
            got = np.asarray(obs).reshape(b, n, size)
            for c in range(b):
                want = _stacked(single_obs[c], agents, size)
                if not np.array_equal(got[c], want):
                    raise AssertionError(
                        f"{name}: copy {c} differs from the env reset with seed {seed + c} "
                        f"at step {t} (max |Δobs| = {np.max(np.abs(got[c] - want)):.3g})"
                    )
            if t == s.steps:
                break
            force = 0.2 * s.config.action_bound * rng.uniform(-1, 1, size=(b, n, d))
            force = force.astype(np.float32)
            if name == "SharedPolicyVecEnv":
                obs, rewards, *_ = venv.step(force.reshape(b * n, d))
                rewards = rewards[::n]
            else:
                obs, rewards, *_ = venv.step(force.reshape(b, n * d))
            for c, e in enumerate(singles):
                u = {a: force[c, i] for i, a in enumerate(agents) if a in e.agents}
                o, r, *_ = e.step(u)
                if r and next(iter(r.values())) != rewards[c]:
                    raise AssertionError(f"{name}: copy {c} reward differs at step {t}")
                if not e.agents:
                    o, _ = e.reset()
                single_obs[c] = o


def _partners(config: EnvConfig) -> list[set[int]]:
    """Agents sharing a constraint with each agent, from the Jacobian's sparsity (at a generic
    configuration near the reference, so no block vanishes by accident)."""
    f = config.formation
    rng = np.random.default_rng(0)
    q = f.reference_positions + 0.05 * _length_scale(config) * rng.normal(size=(f.n_agents, f.dim))
    jac = f.jacobian(q)[0].reshape(-1, f.n_agents, f.dim)
    touches = np.any(np.abs(jac) > 0, axis=2)  # (rows, N)
    shared = (touches.T.astype(int) @ touches.astype(int)) > 0
    np.fill_diagonal(shared, False)
    return [set(np.flatnonzero(row).tolist()) for row in shared]


def _moved(start: Array, k: int, config: EnvConfig) -> Array:
    """``start`` with agent k displaced by about a third of a constraint length, in a direction
    that keeps every pair of agents at least 2 collision radii apart."""
    scale = _length_scale(config)
    for step in (0.37, -0.37, 0.61, -0.61):
        for axis in np.eye(config.dim):
            moved = start.copy()
            moved[k] += step * scale * axis
            gaps = np.linalg.norm(moved[:, None] - moved[None], axis=-1)
            np.fill_diagonal(gaps, np.inf)
            if gaps.min() >= 2 * config.collision_radius:
                return moved
    raise _Skip(f"agent {k} cannot be moved without a near-collision")


def check_observation_locality(s: _Subject) -> None:
    """Moving an agent that shares no constraint with agent i leaves i's observation unchanged
    (at reset and over a few steps with the same forces); the moved agent's own changes. With
    neighbour slots only the constraint part is compared: those slots sense whoever is near."""
    partners = _partners(s.config)
    local = slice(0, s.config.layout.slots.stop)
    n = s.config.n_agents
    pairs = [(i, k) for i in range(n) for k in range(n) if k != i and k not in partners[i]]
    if not pairs:
        raise _Skip("every pair of agents shares a constraint")
    env_a, env_b = s.factory(), s.factory()
    seed = s.seeds[0]
    env_a.reset(seed=seed)
    start = env_a.unwrapped.positions
    agents = list(env_a.possible_agents)
    for i, k in pairs:
        moved = _moved(start, k, s.config)
        obs_a, _ = env_a.reset(seed=seed, options={"initial_positions": start})
        obs_b, _ = env_b.reset(seed=seed, options={"initial_positions": moved})
        rng = np.random.default_rng(seed)
        for t in range(min(s.steps, 3) + 1):
            ai, ak = agents[i], agents[k]
            if ai in obs_a and not np.array_equal(obs_a[ai][local], obs_b[ai][local]):
                raise AssertionError(
                    f"{ai}'s observation changed at step {t} when {ak}, which shares no "
                    f"constraint with it, was moved: observations are not local"
                )
            if t == 0 and ak in obs_a and np.array_equal(obs_a[ak][local], obs_b[ak][local]):
                raise AssertionError(f"moving {ak} did not change its own observation")
            if t == min(s.steps, 3) or not env_a.agents or not env_b.agents:
                break
            u = _random_actions(env_a, rng, scale=0.05)
            obs_a = env_a.step(u)[0]
            obs_b = env_b.step({a: u[a] for a in env_b.agents})[0]


# ============================================================================ physics checks
def _probe_positions(s: _Subject) -> list[Array]:
    """The reference shape and the env's start at each seed."""
    env = s.factory()
    out = [s.config.formation.reference_positions]
    for seed in s.seeds:
        env.reset(seed=seed)
        out.append(env.unwrapped.positions)
    return out


def _central_difference(fn: Callable[[Array], Array], q: Array, h: float) -> Array:
    """∂fn/∂q by central differences, all N·d coordinates in one batched call:
    ``(rows, N·d)`` for fn: (B, N, d) -> (B, rows)."""
    nd = q.size
    steps = h * np.eye(nd).reshape(nd, *q.shape)
    plus, minus = fn(q[None] + steps), fn(q[None] - steps)
    return ((plus - minus) / (2 * h)).reshape(nd, -1).T


def check_constraint_jacobian(s: _Subject) -> None:
    """``Formation.jacobian`` equals central differences of ``Formation.error_vector``."""
    f = s.config.formation
    h = 1e-6 * _length_scale(s.config)
    for q in _probe_positions(s):
        jac = f.jacobian(q)[0]
        fd = _central_difference(f.error_vector, q, h)
        err = np.abs(jac - fd)
        tol = 1e-5 * max(1.0, float(np.abs(fd).max()))
        if err.max() > tol:
            row, col = np.unravel_index(np.argmax(err), err.shape)
            agent, axis = divmod(int(col), f.dim)
            raise AssertionError(
                f"∂e/∂q row {row} ({'/'.join(f.kinds)} constraints), agent {agent} axis {axis}: "
                f"jacobian {jac[row, col]:.6g} vs finite difference {fd[row, col]:.6g}"
            )


def check_energy_gradient(s: _Subject) -> None:
    """``Formation.gradient`` equals central differences of ``Formation.energy``."""
    f = s.config.formation
    h = 1e-6 * _length_scale(s.config)
    for q in _probe_positions(s):
        grad = f.gradient(q)[0].ravel()
        fd = _central_difference(lambda x: f.energy(x)[:, None], q, h)[0]
        tol = 1e-5 * max(1.0, float(np.abs(fd).max()))
        if np.max(np.abs(grad - fd)) > tol:
            k = int(np.argmax(np.abs(grad - fd)))
            agent, axis = divmod(k, f.dim)
            raise AssertionError(
                f"∂V/∂q of agent {agent} axis {axis}: gradient {grad[k]:.6g} vs finite "
                f"difference {fd[k]:.6g}"
            )


def _stable_dt_bound(controller: Any) -> float | None:
    """``controller.max_stable_dt()`` (docs/theory.md §7) where the controller provides it."""
    bound_fn = getattr(controller, "max_stable_dt", None)
    if not callable(bound_fn):
        return None
    bound = float(bound_fn())
    return bound if np.isfinite(bound) and bound > 0 else None


def check_hamiltonian_nonincreasing(s: _Subject) -> None:
    """H^cl (``infos[agent]["hamiltonian"]``) never rises under the paper's controller
    (docs/theory.md §3, forces clipped to the action space) at the env's dt; nominal
    conditions only."""
    if not s.config.conditions.is_nominal:
        raise _Skip("realistic conditions are on: H^cl need not decrease")
    from baselines import PassivityController
    from baselines.metrics import hamiltonian_increase

    env = s.factory()
    controller = PassivityController(env, saturate=True)
    bound = _stable_dt_bound(controller)
    if bound is not None:
        if s.config.dt > bound:
            msg = (
                f"dt = {s.config.dt:g} s exceeds the controller's sampled-data stability bound "
                f"{bound:.4g} s (docs/theory.md §7): H^cl is not expected to decrease"
            )
            warnings.warn(msg, EnvCheckWarning, stacklevel=3)
            raise _Skip(msg)
    horizon = max(s.steps, 40)
    for seed in s.seeds:
        obs, infos = env.reset(seed=seed)
        h = [next(iter(infos.values()))["hamiltonian"]]
        for _ in range(horizon):
            obs, _, terms, truncs, infos = env.step(controller(obs))
            h.append(next(iter(infos.values()))["hamiltonian"])
            if not env.agents:
                break
        monotone, _ = hamiltonian_increase(h)  # within baselines.metrics.H_RTOL · H^cl(0)
        if not monotone:
            t = int(np.argmax(np.diff(h)))
            raise AssertionError(
                f"seed {seed}: H^cl rose by {h[t + 1] - h[t]:.3g} (from {h[t]:.6g}) at step "
                f"{t + 1} under baselines.PassivityController at dt = {s.config.dt:g} s"
            )


def _plant_rhs(_t: float, x: Array, force: Array, masses: Array, friction: Array) -> Array:
    """[q̇, (u − D^r q̇)/m] for the stacked state x = [q, q̇] (docs/theory.md §1)."""
    n_d = force.size
    qdot = x[n_d:].reshape(force.shape)
    return np.concatenate([qdot.ravel(), ((force - friction * qdot) / masses).ravel()])


def check_zoh_matches_ode(s: _Subject) -> None:
    """The exact zero-order hold equals solve_ivp (DOP853, tol 1e-11) of the plant
    q̇ = p/m, ṗ = −D^r q̇ + u (docs/theory.md §1) over a few steps of held random forces."""
    cond = s.config.conditions
    if cond.disturbed or cond.fails:
        raise _Skip("wind, gusts or a failure act on the plant besides the action")
    from scipy.integrate import solve_ivp

    env = s.factory()
    n, d, dt = s.config.n_agents, s.config.dim, s.config.dt
    for seed in s.seeds:
        env.reset(seed=seed)
        sim = env.unwrapped.sim
        m, dr = np.asarray(sim.masses)[0][:, None], np.asarray(sim.friction)[0][:, None]
        x = np.concatenate([env.unwrapped.positions.ravel(), env.unwrapped.velocities.ravel()])
        rng = np.random.default_rng(seed)
        for t in range(min(s.steps, 5)):
            u = _random_actions(env, rng)
            force = np.stack([u[a] for a in env.possible_agents]).astype(float)
            sol = solve_ivp(
                _plant_rhs, (0.0, dt), x, "DOP853", args=(force, m, dr), rtol=1e-11, atol=1e-11
            )
            x = sol.y[:, -1]
            env.step(u)
            dq = np.max(np.abs(env.unwrapped.positions.ravel() - x[: n * d]))
            dv = np.max(np.abs(env.unwrapped.velocities.ravel() - x[n * d :]))
            scale = max(1.0, float(np.max(np.abs(x))))
            if max(dq, dv) > 1e-8 * scale:
                raise AssertionError(
                    f"seed {seed}, step {t + 1}: the env's plant differs from solve_ivp by "
                    f"|Δq| = {dq:.3g}, |Δq̇| = {dv:.3g}"
                )
            if not env.agents:
                break


# ============================================================================ the entry point
#: Every check by name, in the order run. Physics checks run only with ``physics=True``.
API_CHECKS: dict[str, Callable[[_Subject], None]] = {
    "pettingzoo_parallel_api": check_pettingzoo_parallel_api,
    "pettingzoo_seed": check_pettingzoo_seed,
    "pettingzoo_state": check_pettingzoo_state,
    "gymnasium_check_env": check_gymnasium_check_env,
    "sb3_check_env": check_sb3_check_env,
    "sb3_vecenv": check_sb3_vecenv,
    "determinism": check_determinism,
    "vector_matches_single": check_vector_matches_single,
    "observation_locality": check_observation_locality,
}
PHYSICS_CHECKS: dict[str, Callable[[_Subject], None]] = {
    "constraint_jacobian": check_constraint_jacobian,
    "energy_gradient": check_energy_gradient,
    "hamiltonian_nonincreasing": check_hamiltonian_nonincreasing,
    "zoh_matches_ode": check_zoh_matches_ode,
}
CHECKS: dict[str, Callable[[_Subject], None]] = {**API_CHECKS, **PHYSICS_CHECKS}


def _run_one(name: str, fn: Callable[[_Subject], None], s: _Subject) -> CheckResult:
    try:  # PettingZoo's tests print their progress: kept out of the user's output
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            for pattern in KNOWN_WARNINGS:
                warnings.filterwarnings("ignore", message=pattern)
            fn(s)
    except _Skip as skip:
        return CheckResult(name, "skipped", str(skip))
    except Exception as exc:  # noqa: BLE001 - every failure is reported by its check's name
        where = traceback.extract_tb(exc.__traceback__)[-1]
        detail = str(exc) or type(exc).__name__
        if where.filename != __file__:  # raised by a library checker or the env: say where
            detail += f" [{type(exc).__name__} at {Path(where.filename).name}:{where.lineno}]"
        return CheckResult(name, "failed", detail)
    return CheckResult(name, "passed")


def check_formation_env(
    env_or_factory: Any,
    *,
    seeds: int | Sequence[int] = (0, 1),
    steps: int = 20,
    physics: bool = True,
    skip: Iterable[str] = (),
    raise_on_failure: bool = True,
) -> EnvCheckReport:
    """Run every check on a formation env and report each failed one by name.

    Args:
        env_or_factory: a PettingZoo Parallel env of this suite (or a wrapper around one), or a
            callable ``() -> env`` building a fresh one (preferred: checks build several).
        seeds: reset seeds used by the seeded checks.
        steps: steps per rollout (API checks: ``num_cycles``).
        physics: also run :data:`PHYSICS_CHECKS` (Jacobians, H^cl, the plant vs an ODE).
        skip: names of checks (keys of :data:`CHECKS`) not to run.
        raise_on_failure: raise :class:`EnvCheckError` listing every failed check (default);
            ``False`` returns the report for inspection.

    Returns:
        :class:`EnvCheckReport` with one :class:`CheckResult` per check (``.ok``, ``.failures``).
    """
    skip = {skip} if isinstance(skip, str) else set(skip)
    unknown = skip - set(CHECKS)
    if unknown:
        raise ValueError(f"skip names unknown checks {sorted(unknown)}; known: {list(CHECKS)}")
    subject = _subject(env_or_factory, seeds, steps)
    label = f"check_formation_env({subject.task}, {subject.config.formation!r})"
    report = EnvCheckReport(label)
    for name, fn in (CHECKS if physics else API_CHECKS).items():
        if name in skip:
            report.results.append(CheckResult(name, "skipped", "skipped by the caller"))
        else:
            report.results.append(_run_one(name, fn, subject))
    if raise_on_failure:
        report.raise_on_failure()
    return report


# ============================================================================ pytest helper
def parametrize_envs(
    factories: Mapping[str, EnvFactory], **check_kwargs: Any
) -> Callable[[EnvFactory], None]:
    """A pytest test running :func:`check_formation_env` once per named factory::

        test_my_envs = parametrize_envs({"triangle": make_triangle_env, "kite": make_kite})

    ``check_kwargs`` are passed on (``seeds=``, ``steps=``, ``physics=``, ``skip=``).
    """
    import pytest

    if not isinstance(factories, Mapping) or not factories:
        raise ValueError("factories must be a non-empty dict name -> () -> env")
    bad = [name for name, fn in factories.items() if not callable(fn)]
    if bad:
        raise ValueError(f"factories {bad} are not callables () -> env")
    names = list(factories)

    @pytest.mark.parametrize("env_name", names, ids=names)
    def test_formation_env(env_name: str) -> None:
        check_formation_env(factories[env_name], **check_kwargs)

    return test_formation_env


__all__ = [
    "API_CHECKS",
    "CHECKS",
    "PHYSICS_CHECKS",
    "CheckResult",
    "EnvCheckError",
    "EnvCheckReport",
    "EnvCheckWarning",
    "check_formation_env",
    "config_kwargs",
    "parametrize_envs",
]

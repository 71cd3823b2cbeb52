"""formation_rl.tank: the passive residual's energy accounting, and attempts to break it.

The guarantee of docs/theory.md §8: with the tank rules, each agent's tank is debited at least
the work its residual really did over each step (so H^cl + Σ T rises by no more than the
baseline's sampled-data excess E_k), T_i ∈ [0, T_max], whatever the residual policy. The
"really did" is measured here from the ground truth of the engine (true Δq_i, the force the
actuator applied), never from the tank's own prediction (local float32 observation, nominal
model); the work formula itself is checked against a fine RK4 integration of the plant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from formation_envs import Bearing, Displacement, Distance, Formation  # noqa: E402
from formation_envs.config import make_config  # noqa: E402
from formation_envs.engine import Engine  # noqa: E402
from formation_envs.perturbations import saturate  # noqa: E402
from formation_envs.sb3 import SharedPolicyVecEnv  # noqa: E402
from formation_envs.tasks import TASKS  # noqa: E402
from formation_rl.action_maps import ActionMap, make_action_map  # noqa: E402
from formation_rl.baseline import baseline_controller  # noqa: E402
from formation_rl.tank import (  # noqa: E402
    DEFAULT_CAPACITY,
    DEFAULT_INITIAL,
    EnergyTanks,
    quadratic_scale,
)
from formation_rl.wrappers import ResidualVecEnv  # noqa: E402

TASK_NAMES = sorted(TASKS)
ADVERSARIES = ("random", "adversarial", "bang-bang")
#: The tank predicts W_i from agent i's float32 observation of ξ_i; the true ξ_i differs by
#: float32 rounding (relative 6e-8), i.e. ≈ 1e-8 J per step at these speeds and forces.
TOL = 1e-7


# ------------------------------------------------------------------------------ the work
def _applied(command, bound, limit=None, kind="norm"):
    """What the plant receives (independent of formation_rl.tank): clip, float32, actuator."""
    u = np.clip(command, -bound, bound).astype(np.float32).astype(float)
    return u if limit is None else saturate(u, limit, kind)[0]


def _rk4_work(xi, v, force, share, masses, friction, dt, substeps=400):
    """∫ ξᵀ share dt over one hold, integrating m ξ̇ = −D^r (ξ + v*) + force with RK4."""
    h = dt / substeps
    m, fr = masses[:, None], friction[:, None]

    def rhs(x):
        return (-fr * (x + v) + force) / m

    w = np.zeros(xi.shape[0])
    x = xi.copy()
    for _ in range(substeps):  # the work's integrand is linear in ξ: integrate it alongside
        k1 = rhs(x)
        k2 = rhs(x + 0.5 * h * k1)
        k3 = rhs(x + 0.5 * h * k2)
        k4 = rhs(x + h * k3)
        p1 = np.sum(x * share, -1)
        p2 = np.sum((x + 0.5 * h * k1) * share, -1)
        p3 = np.sum((x + 0.5 * h * k2) * share, -1)
        p4 = np.sum((x + h * k3) * share, -1)
        w += h / 6 * (p1 + 2 * p2 + 2 * p3 + p4)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return w


@pytest.mark.parametrize("limit, kind", [(None, "norm"), (1.5, "norm"), (1.5, "box")])
def test_work_matches_a_fine_integration_of_the_plant(rng, limit, kind):
    """W_i of the tank = ∫ ξ_iᵀ ũ^res_i dt along the exact plant (friction, masses ≠ 1)."""
    n = 4
    masses, friction = rng.uniform(0.5, 2.0, n), rng.uniform(0.0, 0.8, n)
    kw = {} if limit is None else {"force_limit": limit, "force_limit_kind": kind}
    cfg = make_config("distance", masses=masses.tolist(), friction=friction.tolist(), dt=0.1, **kw)
    bound = cfg.max_force
    tanks = EnergyTanks(cfg, bound, num_envs=8)
    v = np.asarray(cfg.target_velocity, dtype=float)
    for _ in range(2):
        xi = rng.normal(size=(8, n, 2))
        base = rng.uniform(-1.2, 1.2, (8, n, 2))
        command = base + rng.uniform(-2, 2, (8, n, 2))
        applied0 = _applied(base, bound, limit, kind)
        applied = _applied(command, bound, limit, kind)
        ours = tanks.plant.work(xi, tanks.plant.applied(base), command)
        ref = np.stack(
            [
                _rk4_work(xi[b], v, applied[b], applied[b] - applied0[b], masses, friction, 0.1)
                for b in range(8)
            ]
        )
        np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-12)


def test_quadratic_scale_is_the_largest_feasible_scaling(rng):
    alpha = rng.uniform(0, 2, 2000) * (rng.uniform(size=2000) > 0.1)
    beta = rng.normal(size=2000)
    level = rng.uniform(0, 1, 2000) * (rng.uniform(size=2000) > 0.1)
    s = quadratic_scale(alpha, beta, level)
    grid = np.linspace(0, 1, 4001)
    w = beta[:, None] * grid + alpha[:, None] * grid**2
    best = np.array([grid[ok].max() for ok in w <= level[:, None]])
    assert np.all(beta * s + alpha * s**2 <= level + 1e-12)
    assert np.all(s >= best - 1e-12)  # no feasible grid point beyond s
    assert np.all((s >= 0) & (s <= 1))


def test_scaled_work_fits_the_tank_exactly(rng):
    """Every s the tank picks (quadratic or bisection) has W(s) ≤ T in floats: T − W ≥ 0."""
    for kw in ({}, {"force_limit": 1.0}, {"force_limit": 1.0, "force_limit_kind": "box"}):
        cfg = make_config("bearing", **kw)
        tanks = EnergyTanks(cfg, cfg.max_force, num_envs=256)
        tanks.levels = rng.uniform(0, 0.05, tanks.levels.shape) * (rng.uniform(size=(256, 4)) > 0.2)
        xi = rng.normal(size=(256, 4, 2))
        base = rng.uniform(-1, 1, (256, 4, 2))
        res = rng.uniform(-3, 3, (256, 4, 2))
        s, w = tanks.scale(xi, base, res)
        assert np.all(w <= tanks.levels) and np.all((s >= 0) & (s <= 1))
        assert (s < 1).mean() > 0.3  # the tanks did bind
        before = tanks.levels.copy()
        tanks.draw(xi, base, res)
        assert np.all(tanks.levels >= 0)
        np.testing.assert_array_equal(tanks.levels, np.minimum(DEFAULT_CAPACITY, before - w))


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"tank_capacity": 0.0}, "tank_capacity must be > 0"),
        ({"tank_capacity": float("nan")}, "tank_capacity must be a finite number"),
        ({"tank_initial": -1.0}, "tank_initial must be a finite number ≥ 0"),
        ({"tank_initial": 3.0}, "tank_initial 3.0 J exceeds tank_capacity 2.0 J"),
        ({"tank_initial": "1"}, "tank_initial must be a number"),
    ],
)
def test_bad_tank_settings_are_named(bad, match):
    kw = {"tank_capacity": DEFAULT_CAPACITY, "tank_initial": DEFAULT_INITIAL, **bad}
    with pytest.raises(ValueError, match=match):
        ActionMap("passive", 1.0, 2.0, **kw)
    with pytest.raises(ValueError, match="need mode='passive'"):
        ActionMap("residual", 1.0, 2.0, tank_capacity=1.0, tank_initial=1.0)
    amap = make_action_map(make_config("distance"), 100.0, "passive")
    assert (amap.tank_capacity, amap.tank_initial) == (DEFAULT_CAPACITY, DEFAULT_INITIAL)


# ------------------------------------------------------------------------------ rollouts
@dataclass
class Record:
    """One batched rollout: H^cl (T+1, B), tanks (T+1, B, N), true residual work W (T, B, N),
    the baseline-alone excess from the same states E^base (T, B), valid steps (T, B)."""

    H: np.ndarray
    T: np.ndarray
    W: np.ndarray
    E_base: np.ndarray
    valid: np.ndarray
    debited: np.ndarray
    capacity: float

    @property
    def excess(self) -> np.ndarray:
        """E_k = ΔH^cl − Σ_i W_i (eq. 8.2), (T, B)."""
        return np.diff(self.H, axis=0) - self.W.sum(-1)

    @property
    def stored_rise(self) -> np.ndarray:
        """Δ(H^cl + Σ_i T_i), (T, B)."""
        return np.diff(self.H + self.T.sum(-1), axis=0)


def _actions(kind, obs, d, rng):
    xi = obs[..., :d]
    if kind == "adversarial":  # pushes energy in: a_i = ξ_i / |ξ_i|
        return xi / np.maximum(np.linalg.norm(xi, axis=-1, keepdims=True), 1e-12)
    if kind == "random":
        return rng.uniform(-1, 1, xi.shape)
    return rng.choice([-1.0, 1.0], xi.shape)  # bang-bang: every component at ±1


def run_tanks(task, mode, adversary, copies, steps, seed=0, scale=None, **env_kw) -> Record:
    """Drive ``ResidualVecEnv(mode)`` with a residual policy; measure the truth alongside."""
    venv = ResidualVecEnv(
        SharedPolicyVecEnv(task, copies, seed=seed, max_steps=10 * steps, **env_kw), mode, scale
    )
    eng = venv.venv.engine
    cfg = eng.config
    n, d, b = cfg.n_agents, cfg.dim, copies
    cond = cfg.conditions
    twin = Engine(cfg, b)  # the baseline alone, from the same states
    ctrl = baseline_controller(cfg)
    rng = np.random.default_rng(seed)
    obs = venv.reset().reshape(b, n, -1)
    H = [np.array([i["hamiltonian"] for i in venv.venv.reset_infos[::n]])]
    capacity = venv.tanks.capacity if venv.tanks is not None else 0.0
    T = [venv.tanks.levels.copy() if venv.tanks is not None else np.zeros((b, n))]
    W, E_base, valid, debited = [], [], [], []
    alive = np.ones(b, dtype=bool)
    v = np.asarray(cfg.target_velocity, dtype=float)
    for _ in range(steps):
        a = _actions(adversary, obs, d, rng)
        q0, v0 = eng.sim.q.copy(), eng.sim.qdot.copy()
        base = _applied(ctrl.batch(eng.last_obs), cfg.max_force, cond.force_limit,
                        cond.force_limit_kind)  # fmt: skip
        twin.sim.set_state(q0, v0)
        h0 = twin.sim.hamiltonian().copy()
        twin.sim.step(base)
        E_base.append(twin.sim.hamiltonian() - h0)
        flat, _, dones, infos = venv.step(a.reshape(b * n, d).astype(np.float32))
        obs = flat.reshape(b, n, -1)
        share = eng.applied_force - base  # the applied force's residual share
        W.append(np.einsum("bni,bni->bn", share, eng.sim.q - q0 - v * cfg.dt))
        H.append(np.array([i["hamiltonian"] for i in infos[::n]]))
        T.append(np.array([i.get("tank", 0.0) for i in infos]).reshape(b, n))
        debited.append(venv.tanks.last_work.copy() if venv.tanks is not None else W[-1])
        alive &= ~dones[::n]  # no episode ends in these runs unless a copy terminates
        valid.append(alive.copy())
    return Record(
        np.array(H), np.array(T), np.array(W), np.array(E_base), np.array(valid),
        np.array(debited), capacity,
    )  # fmt: skip


def assert_tank_bound(r: Record) -> None:
    """T_i ∈ [0, T_max]; per agent and step ΔT_i ≤ −W_i (true work), i.e.
    Δ(H^cl + ΣT) ≤ E_k."""
    ok = r.valid
    assert np.all(r.T >= 0.0), "a tank went negative"
    assert np.all(r.T <= r.capacity)
    gap = np.diff(r.T, axis=0) + r.W  # ΔT_i + W_i ≤ 0 up to the observation's rounding
    worst = float(np.max(np.where(ok[..., None], gap, -np.inf)))
    assert worst <= TOL, f"a tank was charged {worst:.3g} J less than its residual's work"
    rise = np.where(ok, r.stored_rise - r.excess, -np.inf)
    assert float(rise.max()) <= r.T.shape[-1] * TOL


def random_formation(kind: str, dim: int, rng) -> Formation:
    pts = rng.uniform(-1.5, 1.5, (5, dim))
    cls = {"displacement": Displacement, "distance": Distance, "bearing": Bearing}[kind]
    cons = [cls(i, j) for i in range(5) for j in range(i + 1, 5)]
    return Formation.from_shape(pts, cons)


@pytest.mark.parametrize("adversary", ADVERSARIES)
@pytest.mark.parametrize("task", TASK_NAMES)
def test_passive_tanks_hold_on_every_task(task, adversary):
    r = run_tanks(task, "passive", adversary, copies=64, steps=100, scale=4.0)
    assert_tank_bound(r)
    assert r.T.min() < 0.5 * DEFAULT_INITIAL or adversary != "adversarial"  # it was spent


@pytest.mark.parametrize("task", TASK_NAMES)
def test_the_same_check_fails_without_tanks(task):
    """mode='residual': the same adversary's work is not paid for by anything."""
    r = run_tanks(task, "residual", "adversarial", copies=16, steps=100, scale=4.0)
    with pytest.raises(AssertionError, match="less than its residual's work"):
        assert_tank_bound(r)


@pytest.mark.parametrize(("kind", "dim"), [("displacement", 2), ("distance", 2), ("distance", 3),
                                           ("bearing", 2), ("bearing", 3)])  # fmt: skip
@pytest.mark.filterwarnings("ignore:control period dt")  # some are sampled-data unstable: fine
def test_passive_tanks_hold_on_random_formations(kind, dim, rng):
    f = random_formation(kind, dim, rng)
    for adversary in ADVERSARIES:
        r = run_tanks(kind, "passive", adversary, copies=16, steps=60, scale=4.0, formation=f)
        assert_tank_bound(r)


@pytest.mark.parametrize("task", TASK_NAMES)
def test_saturated_actuator_keeps_the_bound(task):
    """Under 'saturated' the work is that of the applied force's residual share."""
    r = run_tanks(task, "passive", "adversarial", copies=32, steps=100, scale=4.0,
                  conditions="saturated")  # fmt: skip
    assert_tank_bound(r)


PAPER = [(t, p) for t in TASK_NAMES for p in TASKS[t].presets]


@pytest.mark.parametrize(("task", "preset"), PAPER)
def test_paper_examples_stored_energy_never_increases(task, preset):
    """On the paper's examples at the default dt the baseline's excess is ≤ 0 from every
    visited state, so H^cl + ΣT is non-increasing under the adversary; without tanks the
    same adversary raises H^cl (where the damping does not out-pace it)."""
    r = run_tanks(task, "passive", "adversarial", copies=2, steps=200, scale=4.0, preset=preset)
    assert_tank_bound(r)
    assert r.E_base.max() <= 1e-12
    assert r.stored_rise.max() <= r.T.shape[-1] * TOL
    if task in ("displacement", "distance", "bearing"):  # v* = (1, 1): the damping is weaker
        assert np.diff(r.H, axis=0).max() > 0.1  # the tank's energy did reach H^cl
        plain = run_tanks(task, "residual", "adversarial", copies=2, steps=200, scale=4.0,
                          preset=preset)  # fmt: skip
        assert np.diff(plain.H, axis=0).max() > 0.5
        assert plain.H[-1].max() > r.H[-1].max() + 1.0


@pytest.mark.parametrize("conditions", ["mismatch", "windy", "noisy", "hard"])
def test_energy_budget_under_disturbances(conditions):
    """Outside the nominal plant: Σ_k W_k (debited) ≤ T_0 − T_K per agent, T ≥ 0."""
    r = run_tanks("distance", "passive", "adversarial", copies=32, steps=150, scale=4.0,
                  conditions=conditions)  # fmt: skip
    assert np.all(r.T >= 0)
    spent = r.debited.sum(axis=0)
    assert np.all(spent <= DEFAULT_INITIAL - r.T[-1] + 1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("task", TASK_NAMES)
def test_passive_tanks_hold_long(task):
    for adversary in ADVERSARIES:
        for cond in (None, "saturated"):
            kw = {} if cond is None else {"conditions": cond}
            r = run_tanks(task, "passive", adversary, copies=256, steps=400, scale=4.0, **kw)
            assert_tank_bound(r)

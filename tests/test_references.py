"""Tuned gains and optimal references: the stiffness gain k_f, the stored tuned gains, the exact
LQR of the displacement task and the linearised LQR (baselines.tuned, baselines.optimal)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import minimize

from baselines import Gains, PassivityController, formation_force
from baselines.evaluate import load_policy, main, make_env
from baselines.metrics import episode_metrics
from baselines.optimal import (
    ExactLQR,
    LinearisedLQR,
    kkt_residual,
    linear_model,
    riccati_plan,
    solve_box_qp,
)
from baselines.rollout import rollout
from baselines.tuned import TUNE_SEED, TUNED_GAINS_FILE, episode_costs, tune, tuned_gains
from formation_envs.config import make_config
from formation_envs.dynamics import zoh_step
from formation_envs.engine import Engine
from formation_envs.observation import ObservationBuilder
from formation_rl.config import EVAL_SEED


# ------------------------------------------------------------------------ the stiffness gain
def test_k_f_scales_the_formation_term_only():
    env = make_env("distance", None, "nominal")
    obs, _ = env.reset(seed=3)
    o = np.stack(list(obs.values()))[None].astype(float)
    layout = env.unwrapped.layout
    # no damping: u^f = −k_f Jᵀe, exactly k_f times the paper's
    f1 = formation_force(layout, o, Gains(D_d=0.0))
    f3 = formation_force(layout, o, Gains(D_d=0.0, k_f=3.0))
    np.testing.assert_allclose(f3, 3.0 * f1, rtol=1e-12, atol=1e-12)
    # the compiled path (batch) and the per-agent dict path agree with k_f ≠ 1
    ctrl = PassivityController(env, Gains(k_f=2.5), clip=False)
    by_dict = np.stack(list(ctrl(obs).values()))
    np.testing.assert_allclose(ctrl.batch(o)[0], by_dict, rtol=1e-6, atol=1e-6)
    assert Gains().k_f == 1.0
    with pytest.raises(ValueError, match="k_f"):
        Gains(k_f=-1.0)


@pytest.mark.parametrize("task", ["displacement", "distance"])
def test_stiffness_gain_keeps_the_scaled_energy_non_increasing(task):
    """H^cl' = ½ Σ m|ξ|² + k_f V is non-increasing along the continuous closed loop of the
    controller (from observations) with k_f = 3 (docs/theory.md §3)."""
    k_f = 3.0
    cfg = make_config(task, preset="paper")
    f, v = cfg.formation, np.asarray(cfg.target_velocity)
    ctrl = PassivityController.from_config(cfg, Gains(k_f=k_f), clip=False)
    builder = ObservationBuilder(f)
    n, d = f.n_agents, f.dim

    def rhs(_t, x):
        q, qd = x[: n * d].reshape(1, n, d), x[n * d :].reshape(1, n, d)
        u = ctrl.batch(builder.build(q, qd, v[None]))
        return np.concatenate([qd.ravel(), u.ravel()])  # m = 1, D^r = 0

    x0 = np.concatenate([np.asarray(cfg.initial_positions).ravel(), np.zeros(n * d)])
    times = np.linspace(0.0, 10.0, 401)
    sol = solve_ivp(rhs, (0, 10), x0, method="DOP853", t_eval=times, rtol=1e-11, atol=1e-11)
    q, qd = sol.y[: n * d].T.reshape(-1, n, d), sol.y[n * d :].T.reshape(-1, n, d)
    h = 0.5 * np.sum((qd - v) ** 2, axis=(1, 2)) + k_f * f.energy(q)
    assert np.max(np.diff(h)) <= 1e-8 * h[0]
    assert h[-1] < 0.5 * h[0]  # and it does dissipate


def test_a_stiffer_spring_shortens_the_stable_control_period():
    from baselines.stability import max_stable_dt

    cfg = make_config("displacement", conditions="nominal")
    assert max_stable_dt(cfg, Gains(k_f=20.0)) < 0.5 * max_stable_dt(cfg, Gains())


# ------------------------------------------------------------------------ tuned gains
def test_tuned_gains_load_from_the_stored_file():
    table = json.loads(TUNED_GAINS_FILE.read_text())["gains"]
    for task, by_cond in table.items():
        for cond, stored in by_cond.items():
            g = Gains.tuned(task, cond)
            assert {k: getattr(g, k) for k in stored} == stored
    assert "hard" in table["distance"]


def test_tuned_gains_name_what_is_missing(tmp_path):
    with pytest.raises(ValueError, match="task 'nope'"):
        tuned_gains("nope", "hard")
    with pytest.raises(ValueError, match="conditions 'windy'"):
        tuned_gains("distance", "windy")
    with pytest.raises(ValueError, match="missing"):
        tuned_gains("distance", "hard", path=tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="unreadable"):
        tuned_gains("distance", "hard", path=bad)


def test_evaluate_runs_the_tuned_gains_by_name(capsys):
    env = make_env("distance", None, "hard")
    assert load_policy("tuned", env).gains == Gains.tuned("distance", "hard")
    assert main(["--task", "distance", "--conditions", "hard", "--policy", "tuned",
                 "--episodes", "2", "--no-progress"]) == 0  # fmt: skip
    assert "| tuned |" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:  # gains were tuned for nominal and hard only
        main(["--task", "distance", "--policy", "tuned", "--episodes", "1", "--no-progress",
              "--conditions", "windy"])  # fmt: skip
    assert exc.value.code == 2


def test_tuned_gains_exist_for_benchmark_conditions_only():
    env = make_env("distance", None, {"obs_noise_std": 0.01})
    with pytest.raises(ValueError, match="benchmark conditions"):
        load_policy("tuned", env)


def test_the_search_improves_on_the_paper_gains_on_its_training_seeds():
    seeds, grid = [TUNE_SEED, TUNE_SEED + 1], {"D_t": (3.0,), "damping": (1.0,), "k_f": (3.0,)}
    res = tune("displacement", "nominal", seeds=seeds, max_evaluations=6, grid=grid)
    assert set(res["gains"]) == {"D_t", "D_f", "k_f"}  # the task's damping only
    assert res["train_cost"] < res["paper_train_cost"]
    got = episode_costs(
        "displacement", "nominal", Gains(**res["gains"]), [TUNE_SEED, TUNE_SEED + 1]
    )
    assert got.mean() == pytest.approx(res["train_cost"], rel=1e-12)


def test_tuned_gains_beat_the_paper_gains_on_held_out_seeds():
    seeds = [EVAL_SEED + j for j in range(8)]  # evaluation seeds: never seen by the search
    assert not set(seeds) & set(range(TUNE_SEED, TUNE_SEED + 1000))
    paper = episode_costs("bearing", "nominal", Gains(), seeds)
    tuned = episode_costs("bearing", "nominal", Gains.tuned("bearing", "nominal"), seeds)
    assert tuned.mean() < 0.8 * paper.mean()


# ------------------------------------------------------------------------ exact LQR
def _true_cost(cfg, q0, U):
    """The env's episode cost of the plan U (T, N, d) from rest at q0, by the plant's ZOH and
    the formation's own energy: dt Σ (H^cl(x_{k+1}) + w|u_k|²)."""
    m, fr, v = np.asarray(cfg.masses)[None], np.asarray(cfg.friction)[None], cfg.target_velocity
    q, qd, total = q0[None], np.zeros_like(q0)[None], 0.0
    for u in U:
        q, qd = zoh_step(q, qd, u[None], m, fr, cfg.dt)
        h = 0.5 * np.sum(m[..., None] * (qd - v) ** 2) + cfg.formation.energy(q)[0]
        total += cfg.dt * (h + cfg.effort_weight * np.sum(u * u))
    return total


def test_box_qp_matches_a_brute_force_minimisation_on_a_short_horizon():
    cfg = make_config("displacement", conditions="nominal", max_steps=3, max_force=1.5)
    rng = np.random.default_rng(0)
    q0 = cfg.formation.reference_positions + rng.normal(0.0, 0.6, (4, 2))
    lqr = ExactLQR(cfg)
    x0 = lqr.initial_state(q0, np.zeros((4, 2)), 0.0)
    U, iterations = solve_box_qp(lqr.model, x0, 3, -1.5, 1.5)
    assert iterations >= 1 and np.any(np.abs(U) == 1.5)  # the bound is active here
    shape = (3, 4, 2)
    brute = minimize(
        lambda u: _true_cost(cfg, q0, u.reshape(shape)),
        np.zeros(24),
        method="L-BFGS-B",
        bounds=[(-1.5, 1.5)] * 24,
        options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 10_000},
    )
    best = _true_cost(cfg, q0, U.reshape(shape))
    assert best <= brute.fun + 1e-10
    np.testing.assert_allclose(U.ravel(), brute.x, atol=1e-4)
    # the model's cost is the true cost, and the unconstrained plan leaves the box
    assert lqr.model.cost(x0, U) == pytest.approx(best, rel=1e-12)
    assert np.max(np.abs(riccati_plan(lqr.model, x0, 3))) > 1.5


def test_played_back_optimum_reproduces_its_cost_in_the_env():
    env = make_env("displacement", None, "nominal", max_steps=60)
    cfg = env.unwrapped.config
    seeds = [EVAL_SEED, EVAL_SEED + 1]
    costs = [episode_metrics(t).cost for t in rollout(env, ExactLQR(env), seeds)]
    engine = Engine(cfg, len(seeds))
    for c, s in enumerate(seeds):
        engine.seed(s, c)
    engine.reset()
    lqr = ExactLQR(env)
    model, bound = linear_model(cfg), float(cfg.max_force)
    for c, cost in enumerate(costs):
        x0 = lqr.initial_state(engine.sim.q[c], engine.sim.qdot[c], 0.0)
        U, _ = solve_box_qp(model, x0, cfg.max_steps, -bound, bound)
        assert kkt_residual(model, x0, U, -bound, bound) < 1e-8
        played = U.astype(np.float32).astype(float)  # the env's action dtype
        assert cost == pytest.approx(model.cost(x0, played), rel=1e-12, abs=0)
        assert cost == pytest.approx(model.cost(x0, U), rel=1e-10, abs=0)
    assert np.any(np.abs(U) == bound)  # the box is active on these starts


def test_exact_lqr_refuses_what_it_cannot_solve_exactly():
    with pytest.raises(ValueError, match="displacement"):
        ExactLQR(make_env("distance", None, "nominal"))
    with pytest.raises(ValueError, match="nominal"):
        ExactLQR(make_env("displacement", None, "hard"))


# ------------------------------------------------------------------------ linearised LQR
@pytest.mark.parametrize("task", ["displacement", "bearing", "angle"])
def test_linearised_lqr_is_no_worse_than_the_paper_baseline(task):
    env = make_env(task, None, "nominal", max_steps=200)
    seeds = [TUNE_SEED + j for j in range(4)]
    ref = [episode_metrics(t).cost for t in rollout(env, LinearisedLQR(env), seeds)]
    paper = [episode_metrics(t).cost for t in rollout(env, PassivityController(env), seeds)]
    assert np.all(np.array(ref) <= np.array(paper))
    if task == "displacement":  # and on a quadratic task, no better than the exact optimum
        exact = [episode_metrics(t).cost for t in rollout(env, ExactLQR(env), seeds)]
        assert np.all(np.array(exact) <= np.array(ref) + 1e-12)


@pytest.mark.parametrize(("name", "task"), [("lqr", "displacement"), ("tvlqr", "angle")])
def test_references_drive_a_pettingzoo_env_as_in_the_batched_rollout(name, task):
    env = make_env(task, None, "nominal", max_steps=40)
    policy = load_policy(name, env)
    obs, _ = env.reset(seed=5)
    cost = 0.0
    while env.agents:
        obs, rewards, *_ = env.step(policy(obs))
        cost -= rewards["agent_0"]
    batched = make_env(task, None, "nominal", max_steps=40)
    trace = rollout(batched, load_policy(name, batched), [5])[0]
    assert cost == pytest.approx(episode_metrics(trace).cost, rel=1e-12)


def test_tune_gains_script_rejects_unknown_names(capsys):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "tune_gains.py"
    spec = importlib.util.spec_from_file_location("tune_gains", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    for argv in (["--tasks", "nope"], ["--conditions", "stormy"]):
        with pytest.raises(SystemExit) as exc:
            script.main(argv)
        assert exc.value.code == 2
        assert "error: unknown task or conditions" in capsys.readouterr().err

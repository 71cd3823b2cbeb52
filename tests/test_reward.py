"""The training reward option ``reward=`` (docs/theory.md §12): the default is the honest
reward bit for bit, ``"log"`` is −dt · log(1 + min(c_k, C)/s) with an early end once c_k > C,
charged the rest of the horizon at log(1 + C/s), so that ending early never pays."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from test_episode_cost import Crash

import formation_envs
from baselines import PassivityController
from baselines.evaluate import make_env
from baselines.rollout import rollout
from formation_envs.config import DEFAULT_DIVERGENCE_COST, make_config
from formation_envs.engine import Engine, episode_rewards, log_rewards
from formation_envs.errors import ArgumentTypeError, ConfigError, UnknownNameError
from formation_envs.tasks import TASKS
from formation_envs.vector import FormationVectorEnv


class Push:
    """The baseline, but agent 0 pushed at full force along +x: the formation diverges."""

    def __init__(self, env) -> None:
        self.base = PassivityController(env, saturate=True)
        self.bound = float(env.action_space(env.possible_agents[0]).high[0])

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        u = np.array(self.base.batch(obs), dtype=float)
        u[:, 0] = 0.0
        u[:, 0, 0] = self.bound
        return u


def _episodes(config, policy, seeds) -> dict[str, np.ndarray]:
    """Run ``policy`` on an engine of ``config`` until every copy ends (as an RL loop sees it):
    per copy the return's negative −Σ r, the end step, terminated, and the steps' costs."""
    b = len(seeds)
    engine = Engine(config, b)
    for c, s in enumerate(seeds):
        engine.seed(s, c)
    getattr(policy, "bind", lambda e: None)(engine)
    act = getattr(policy, "batch", policy)  # the baseline's batched form, or an adversary
    obs = engine.reset()
    live = np.ones(b, dtype=bool)
    total, end = np.zeros(b), np.full(b, config.max_steps)
    terminated = np.zeros(b, dtype=bool)
    costs = np.zeros((config.max_steps, b))
    for k in range(config.max_steps):
        res = engine.step(np.where(live[:, None, None], act(obs), 0.0))
        obs = res.observations
        total += np.where(live, -res.rewards, 0.0)
        costs[k] = np.where(live, res.costs, 0.0)
        ended = live & (res.terminated | res.truncated)
        end[ended] = k + 1
        terminated |= live & res.terminated
        live &= ~ended
        if not live.any():
            break
    return {"cost": total, "end": end, "terminated": terminated, "costs": costs}


def _rho(c: float, s: float, limit: float) -> float:
    """ρ(c) = log(1 + min(c, C)/s), written out with the math module."""
    return math.log(1.0 + min(c, limit) / s)


# ------------------------------------------------------------------ the default
@pytest.mark.parametrize("task", list(TASKS))
def test_the_default_reward_is_the_honest_one_bit_for_bit(task):
    rng = np.random.default_rng(0)
    configs = [make_config(task), make_config(task, reward="cost")]
    engines = [Engine(c, 4) for c in configs]
    cfg = configs[0]
    for e in engines:
        for c in range(4):
            e.seed(c, c)
        e.reset()
    worst = engines[0].worst_cost.copy()  # M_0 = H^cl(s_0)
    for k in range(1, 60):
        u = rng.uniform(-1, 1, (4, cfg.n_agents, cfg.dim)) * cfg.max_force
        a, b = (e.step(u) for e in engines)
        np.testing.assert_array_equal(a.rewards, b.rewards)
        worst, expected = episode_rewards(
            a.costs, worst, np.full(4, k), a.terminated, cfg.max_steps, cfg.dt
        )
        np.testing.assert_array_equal(a.rewards, expected)
        ok = ~a.terminated
        np.testing.assert_array_equal(a.rewards[ok], -cfg.dt * a.costs[ok])
        if (a.terminated | a.truncated).any():
            break


# ------------------------------------------------------------------ the transform
def test_log_rewards_are_the_transform_of_the_step_cost():
    s, limit = 2.0, 50.0
    cfg = make_config("distance", reward="log", reward_scale=s, divergence_cost=limit)
    assert (cfg.reward, cfg.reward_scale, cfg.divergence_cost) == ("log", s, limit)
    engine = Engine(cfg, 3)
    for c in range(3):
        engine.seed(c, c)
    engine.reset()
    rng = np.random.default_rng(1)
    for _ in range(40):
        res = engine.step(rng.uniform(-1, 1, (3, cfg.n_agents, cfg.dim)))
        for c in range(3):
            if res.terminated[c]:
                return
            expected = -cfg.dt * _rho(float(res.costs[c]), s, limit)
            assert res.rewards[c] == pytest.approx(expected, rel=1e-12)
            assert -cfg.dt * math.log1p(limit / s) <= res.rewards[c] <= 0.0


def test_the_log_rule_charges_the_rest_at_its_largest_value():
    horizon, dt, s, limit = 30, 0.1, 1.5, 20.0
    rewards = log_rewards(
        np.array([3.0, 25.0, np.nan, np.inf, 3.0]),
        np.array([5, 5, 5, 5, 30]),
        np.array([False, True, True, True, True]),
        horizon,
        dt,
        s,
        limit,
    )
    worst = math.log(1 + limit / s)
    expected = [
        -dt * math.log(1 + 3.0 / s),
        -dt * (worst + 25 * worst),  # c > C counts as C
        -dt * 26 * worst,  # a non-finite cost counts as C
        -dt * 26 * worst,
        -dt * math.log(1 + 3.0 / s),  # terminated at the horizon: nothing left to charge
    ]
    np.testing.assert_allclose(rewards, expected, rtol=1e-12)


def test_ending_early_never_pays_under_the_log_rule():
    rng = np.random.default_rng(4)
    horizon, dt, s, limit = 40, 0.05, 1.0, 100.0

    def charged(costs, tau):
        steps = np.arange(1, tau + 1)
        done = (steps == tau) & (tau < horizon)
        return -sum(
            log_rewards(np.array([c]), np.array([k]), np.array([d]), horizon, dt, s, limit)[0]
            for c, k, d in zip(costs[:tau], steps, done, strict=True)
        )

    for _ in range(200):
        costs = rng.exponential(1.0, horizon) * rng.choice([0.1, 10.0, 1e3])
        tau = int(rng.integers(1, horizon))
        ended = charged(costs, tau)
        # any continuation (of any costs, divergent or not) costs no more than ending at τ
        tail = rng.exponential(1.0, horizon - tau) * rng.choice([1.0, 1e2, 1e6])
        for later in (tau + 1, horizon):
            assert ended >= charged(np.concatenate([costs[:tau], tail]), later) - 1e-12


# ------------------------------------------------------------------ the envs
@pytest.mark.parametrize("conditions", ["nominal", "hard"])
@pytest.mark.parametrize("task", list(TASKS))
def test_crashing_or_diverging_on_purpose_never_beats_the_baseline_under_log(task, conditions):
    """tests/test_episode_cost.py's adversaries, under the training reward: every episode that
    a collision (Crash) or a divergence (Push) ends early costs more than the baseline's."""
    env = make_env(task, None, conditions, reward="log")
    cfg = env.unwrapped.config
    seeds = list(range(8))
    base = _episodes(cfg, PassivityController(env, saturate=True), seeds)
    for adversary in (Crash(env), Push(env)):
        out = _episodes(cfg, adversary, seeds)
        if isinstance(adversary, Crash):  # a push within "hard"'s 2 N may not diverge in time
            assert out["terminated"].all(), "the crash policy must actually collide"
        for c in np.flatnonzero(out["terminated"]):
            tau = int(out["end"][c])
            played = cfg.dt * sum(
                _rho(x, cfg.reward_scale, cfg.divergence_cost) for x in out["costs"][:tau, c]
            )
            charge = cfg.dt * (cfg.max_steps - tau) * math.log1p(cfg.divergence_cost)
            assert out["cost"][c] == pytest.approx(played + charge, rel=1e-9)
            if base["terminated"][c] and base["end"][c] <= tau:
                continue  # the baseline itself ended first
            assert out["cost"][c] > base["cost"][c], (type(adversary).__name__, c)


def test_a_divergent_formation_ends_at_the_first_step_beyond_the_threshold():
    env = make_env("distance", None, None, reward="log", divergence_cost=200.0)
    out = _episodes(env.unwrapped.config, Push(env), [0])
    tau = int(out["end"][0])
    assert out["terminated"][0] and tau < env.unwrapped.config.max_steps
    assert out["costs"][tau - 1, 0] > 200.0 >= out["costs"][: tau - 1, 0].max()


@pytest.mark.parametrize("conditions", ["nominal", "hard"])
@pytest.mark.parametrize("task", list(TASKS))
def test_the_paper_baseline_stays_far_below_the_divergence_threshold(task, conditions):
    """DEFAULT_DIVERGENCE_COST's claim: on the benchmark's 32 episodes the baseline's per-step
    cost stays below C / 10, so its episodes end as they do under the honest reward."""
    env = make_env(task, None, conditions)
    traces = rollout(env, PassivityController(env, saturate=True), range(1_000_000, 1_000_032))
    w = env.unwrapped.config.effort_weight
    worst = max(
        float(np.max(t.series("hamiltonian")[1:] + w * t.series("control_effort")[1:]))
        for t in traces
    )
    assert worst < DEFAULT_DIVERGENCE_COST / 10


def test_evaluation_measures_the_honest_cost_whatever_the_training_reward():
    honest, log = make_env("bearing", None, "hard"), make_env("bearing", None, "hard", reward="log")
    a = rollout(honest, PassivityController(honest, saturate=True), range(3))
    b = rollout(log, PassivityController(log, saturate=True), range(3))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.rewards, y.rewards)
    assert log.unwrapped.config.honest().reward == "cost"


def _first_rewards(rewards) -> float:
    return float(np.asarray(rewards).reshape(-1)[0])


def test_every_env_form_takes_the_option():
    kw = {"reward": "log", "reward_scale": 3.0, "divergence_cost": 40.0}

    def expected(cfg, cost):
        return -cfg.dt * _rho(float(cost), 3.0, 40.0)

    pz = formation_envs.distance_v0.parallel_env(**kw)
    pz.reset(seed=0)
    _, r, _, _, info = pz.step({a: np.zeros(2) for a in pz.agents})
    c = info["agent_0"]["hamiltonian"]
    assert r["agent_0"] == pytest.approx(expected(pz.config, c))

    g = gym.make("formation_envs/Distance-v0", **kw)
    g.reset(seed=0)
    _, rg, *_ = g.step(np.zeros(g.action_space.shape, dtype=np.float32))
    assert rg == pytest.approx(r["agent_0"])

    vec = FormationVectorEnv("distance", 2, **kw)
    vec.reset(seed=0)
    _, rv, *_ = vec.step(np.zeros(vec.action_space.shape, dtype=np.float32))
    assert rv[0] == pytest.approx(r["agent_0"])
    assert vec.config.reward == "log"

    from formation_envs.sb3 import SharedPolicyVecEnv

    shared = SharedPolicyVecEnv("distance", 2, local_reward=0.5, seed=0, **kw)
    shared.reset()
    _, rs, _, _ = shared.step(np.zeros((shared.num_envs, 2), dtype=np.float32))
    # the agents' rewards average to the team's, and each is bounded like it
    n = shared.n_agents
    assert rs[:n].mean() == pytest.approx(r["agent_0"], rel=1e-6)
    bound = shared.config.dt * math.log1p(40.0 / 3.0) * (1 + 0.5 * (n - 1))
    assert np.all(np.abs(rs) <= bound)


def test_the_torchrl_env_takes_the_option():
    pytest.importorskip("torchrl")
    from formation_envs.torchrl import TorchRLFormationEnv

    env = TorchRLFormationEnv("distance", 2, seed=0, reward="log")
    assert env.config.reward == "log"
    td = env.rand_step(env.reset())
    r = td["next", "agents", "reward"]
    bound = env.config.dt * (env.config.max_steps + 1) * math.log1p(env.config.divergence_cost)
    assert r.shape == (2, env.n_agents, 1) and bool((r <= 0).all()) and bool((r >= -bound).all())


def test_the_benchmarl_tasks_train_on_the_log_reward():
    pytest.importorskip("benchmarl")
    from formation_envs.benchmarl import FormationTask

    for task in FormationTask:
        env = task.get_from_yaml().get_env_fun(2, True, 0, "cpu")()
        assert env.config.reward == "log"


@pytest.mark.parametrize(
    ("kwargs", "error", "named"),
    [
        ({"reward": "lgo"}, UnknownNameError, "did you mean 'log'"),
        ({"reward": 1}, ArgumentTypeError, "reward must be one of"),
        ({"reward": None}, ArgumentTypeError, "reward must be one of"),
        ({"reward": "log", "reward_scale": 0}, ConfigError, "reward_scale"),
        ({"reward": "log", "reward_scale": -1.0}, ConfigError, "reward_scale"),
        ({"reward": "log", "reward_scale": float("nan")}, ConfigError, "reward_scale"),
        ({"reward": "log", "reward_scale": "1"}, ConfigError, "reward_scale"),
        ({"reward": "log", "divergence_cost": float("inf")}, ConfigError, "divergence_cost"),
        ({"reward": "log", "divergence_cost": 1e12}, ConfigError, "divergence_cost"),
        ({"reward": "log", "divergence_cost": True}, ConfigError, "divergence_cost"),
        ({"divergence_cost": 5.0}, ConfigError, "divergence_cost is a parameter of"),
        ({"reward_scale": 5.0}, ConfigError, "reward_scale is a parameter of"),
    ],
)
def test_bad_reward_options_are_named(kwargs, error, named):
    with pytest.raises(error, match=named):
        make_config("distance", **kwargs)


def test_a_misspelt_keyword_suggests_the_reward_option():
    with pytest.raises(TypeError, match="reward_scale"):
        make_config("distance", reward="log", reward_scal=2.0)

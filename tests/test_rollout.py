"""The batched rollout (baselines.rollout) against PettingZoo envs stepped in lockstep.

:func:`lockstep` is the former evaluation path, kept here only as the reference: one PettingZoo
env per episode, all stepped together, the policy called through the PettingZoo API. The
batched rollout must give the same per-episode metrics, bit for bit.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest

from baselines import PassivityController
from baselines.evaluate import load_policy, make_env
from baselines.metrics import episode_metrics
from baselines.rollout import DictPolicy, Trace, as_batch_policy, rollout
from formation_envs.conditions import Conditions, Failure

Array = np.ndarray


# ------------------------------------------------------------------------------ reference
def _first(d: dict[str, Any], default: Any) -> Any:
    return next(iter(d.values())) if d else default


def _record(tr: Trace, info: dict[str, Any], env, record_states: bool) -> None:
    for key, value in info.items():
        if np.isscalar(value):
            tr.info.setdefault(key, []).append(float(value))
    if record_states:
        tr.positions.append(env.unwrapped.positions)
        tr.velocities.append(env.unwrapped.velocities)


def lockstep(
    envs: Sequence[Any],
    policy: Any,
    seeds: Sequence[int],
    *,
    record_states: bool = False,
    options: dict | None = None,
) -> list[Trace]:
    """One episode per PettingZoo env, stepped together until all end (the old path)."""
    traces, obs = [], []
    for env, seed in zip(envs, seeds, strict=True):
        o, infos = env.reset(seed=seed, options=options)
        tr = Trace(dt=float(env.unwrapped.config.dt), seed=seed, config=env.unwrapped.config)
        _record(tr, _first(infos, {}), env, record_states)
        traces.append(tr)
        obs.append(o)
    active = [k for k, env in enumerate(envs) if env.agents]
    batch = getattr(policy, "batch", None)
    while active:
        agents = list(envs[active[0]].possible_agents)
        full = all(list(envs[k].agents) == agents for k in active)
        if batch is not None and full:
            stacked = np.stack([np.stack([obs[k][a] for a in agents]) for k in active])
            forces = np.asarray(batch(stacked), dtype=np.float32)
            actions = [dict(zip(agents, forces[j], strict=True)) for j in range(len(active))]
        else:  # some agents have left (failed and removed): act for the live ones only
            actions = [policy({a: obs[k][a] for a in envs[k].agents}) for k in active]
        still = []
        for k, act in zip(active, actions, strict=True):
            env, tr = envs[k], traces[k]
            o, rewards, terms, truncs, infos = env.step(act)
            obs[k] = o
            tr.rewards.append(float(_first(rewards, 0.0)))
            _record(tr, _first(infos, {}), env, record_states)
            tr.terminated = bool(any(terms.values()))
            tr.truncated = bool(any(truncs.values())) and not tr.terminated
            if env.agents:
                still.append(k)
        active = still
    return traces


class Collider:
    """The baseline plus a pull ``gain · r`` towards each agent's first neighbour: some random
    starts end in a collision (at different steps), others run to the end."""

    def __init__(self, env, gain: float) -> None:
        self.ctrl = PassivityController(env, saturate=True)
        self.layout, self.gain = self.ctrl.layout, gain
        self.bound = env.unwrapped.config.max_force

    def batch(self, obs: Array) -> Array:
        pull = self.layout.unpack(np.asarray(obs, dtype=float))["r1"][..., 0, :]
        return np.clip(self.ctrl.batch(obs) + self.gain * pull, -self.bound, self.bound)

    def __call__(self, obs: dict[str, Array]) -> dict[str, Array]:
        """Live agents only: an absent (removed) agent's row is zeros, its force dropped."""
        full = np.zeros((len(self.ctrl.agents), self.layout.size), dtype=np.float32)
        for i, a in enumerate(self.ctrl.agents):
            if a in obs:
                full[i] = obs[a]
        u = self.batch(full[None])[0]
        return {a: u[i].astype(np.float32) for i, a in enumerate(self.ctrl.agents) if a in obs}


def _compare(task, preset, conditions, seeds, *, policy=None, record_states=False, **kw):
    """Lockstep vs batched: identical metrics, rewards, info series (and states)."""
    envs = [make_env(task, preset, conditions, **kw) for _ in seeds]
    pol = load_policy("baseline", envs[0]) if policy is None else policy(envs[0])
    ref = lockstep(envs, pol, seeds, record_states=record_states)
    new = rollout(envs[0], pol, seeds, record_states=record_states)
    for r, b in zip(ref, new, strict=True):
        assert episode_metrics(r) == episode_metrics(b)
        assert (r.steps, r.terminated, r.truncated) == (b.steps, b.terminated, b.truncated)
        np.testing.assert_array_equal(r.rewards, b.rewards)
        for key, series in b.info.items():
            np.testing.assert_array_equal(r.series(key), series, err_msg=key)
        if record_states:
            np.testing.assert_array_equal(np.asarray(r.positions), b.positions)
            np.testing.assert_array_equal(np.asarray(r.velocities), b.velocities)
    return ref, new


# ------------------------------------------------------------------------------ agreement
SEEDS = [0, 1, 2]


def test_batched_equals_lockstep_on_every_task_and_preset(task_preset):
    task, preset = task_preset
    _compare(task, preset, None, SEEDS, record_states=True, max_steps=60)


CONDITIONS = ["saturated", "mismatch", "noisy", "windy", "delayed", "failure", "hard"]


@pytest.mark.parametrize("conditions", CONDITIONS)
def test_batched_equals_lockstep_under_conditions(task_name, conditions):
    _compare(task_name, None, conditions, SEEDS, max_steps=50)


@pytest.mark.parametrize("mode", ["removed", "inert"])
def test_batched_equals_lockstep_when_an_agent_fails(task_preset, mode):
    task, preset = task_preset
    cond = Conditions(failure=Failure(agent=1, time=0.5, mode=mode), obs_noise_std=0.01)
    (ref, _) = _compare(task, preset, cond, SEEDS, record_states=True, max_steps=40)
    assert ref[0].steps == 40 and ref[0].truncated


def test_a_failure_at_t0_removes_the_agent_before_the_first_step():
    cond = Conditions(failure=Failure(agent=2, time=0.0, mode="removed"))
    _compare("bearing", None, cond, SEEDS, max_steps=30)


COLLIDING = {"collision_radius": 0.3, "max_steps": 100}


@pytest.mark.parametrize("conditions", [None, "hard"])
def test_batched_equals_lockstep_when_episodes_end_by_collision_at_different_steps(conditions):
    ref, new = _compare(
        "distance",
        None,
        conditions,
        list(range(8)),
        policy=lambda env: Collider(env, 20.0),
        record_states=True,
        **COLLIDING,
    )
    lengths = {t.steps for t in new}
    assert any(t.terminated for t in new) and any(t.truncated for t in new), lengths
    assert len(lengths) > 2  # several different episode lengths in one batch


def test_batched_equals_lockstep_with_collisions_after_a_removal():
    cond = Conditions(failure=Failure(agent=1, time=0.2, mode="removed"))
    _, new = _compare(
        "bearing", None, cond, list(range(8)), policy=lambda env: Collider(env, 5.0), max_steps=60
    )
    assert any(t.terminated for t in new) and len({t.steps for t in new}) > 2


def test_batch_size_does_not_change_the_episodes():
    env = make_env("heterogeneous", None, "hard", max_steps=40)
    pol = load_policy("baseline", env)
    seeds = list(range(70))  # ≥ 64 copies: the engine's batch-last observation path
    one = rollout(env, pol, seeds)
    chunked = rollout(env, pol, seeds, max_batch=3)
    assert [episode_metrics(t) for t in one] == [episode_metrics(t) for t in chunked]


def test_dict_policy_adapter_equals_the_batch_method():
    cond = Conditions(failure=Failure(agent=0, time=0.3, mode="removed"))
    env = make_env("angle", "paper", cond, max_steps=30)
    ctrl = load_policy("baseline", env)
    seen: list[list[str]] = []

    def dict_policy(obs: dict[str, Array]) -> dict[str, Array]:
        seen.append(sorted(obs))
        return ctrl(obs)

    a = rollout(env, ctrl, [3, 4])
    b = rollout(env, DictPolicy(dict_policy), [3, 4])
    assert [episode_metrics(t) for t in a] == [episode_metrics(t) for t in b]
    assert seen[0] == [f"agent_{i}" for i in range(4)] and "agent_0" not in seen[-1]


# ------------------------------------------------------------------------------ protocol
class Recorder:
    """A stateful batched policy: records its hooks and the batch it sees."""

    def __init__(self, env) -> None:
        self.ctrl = PassivityController(env, saturate=True)
        self.resets: list[Array] = []
        self.engines: list[Any] = []
        self.shapes: list[tuple] = []

    def reset(self, indices: Array) -> None:
        self.resets.append(np.asarray(indices))

    def bind(self, engine) -> None:
        self.engines.append(engine)

    def __call__(self, obs: Array) -> Array:
        self.shapes.append(obs.shape)
        return self.ctrl.batch(obs)


def test_a_stateful_policy_gets_bind_and_reset_per_engine_and_full_batches():
    env = make_env("distance", None, None, max_steps=5)
    rec = Recorder(env)
    traces = rollout(env, rec, [0, 1, 2, 3, 4], max_batch=3)
    assert len(rec.engines) == 2 and rec.engines[0].num_envs == 3
    assert [r.tolist() for r in rec.resets] == [[0, 1, 2], [0, 1]]
    assert rec.shapes[0] == (3, 4, env.unwrapped.layout.size) and len(rec.shapes) == 10
    # the same episodes as the baseline without hooks
    plain = rollout(env, rec.ctrl, [0, 1, 2, 3, 4])
    assert [t.rewards.tolist() for t in traces] == [t.rewards.tolist() for t in plain]


def test_finished_copies_stop_counting_and_get_no_force():
    env = make_env("distance", None, None, **COLLIDING)
    forces: list[Array] = []

    class Spy(Collider):
        def batch(self, obs):
            u = super().batch(obs)
            forces.append(u)
            return u

    traces = rollout(env, Spy(env, 20.0), list(range(8)))
    first = min(t.steps for t in traces)
    assert first < max(t.steps for t in traces)
    for t in traces:
        assert len(t.rewards) == t.steps and len(t.series("hamiltonian")) == t.steps + 1
    # the policy still sees every copy (a stateful policy keeps its indexing) …
    assert len(forces) == max(t.steps for t in traces) and forces[-1].shape[0] == 8


def test_policy_errors_name_the_problem():
    env = make_env("distance", None, None, max_steps=5)
    with pytest.raises(ValueError, match=r"forces of shape \(2, 4\)"):
        rollout(env, lambda obs: np.zeros(obs.shape[:2]), [0, 1])
    with pytest.raises(ValueError, match="wrap .* in baselines.rollout.DictPolicy"):
        rollout(env, lambda obs: {"agent_0": np.zeros(2)}, [0])
    with pytest.raises(ValueError, match=r"action for agent_1 must have shape \(2,\).*missing"):
        rollout(env, DictPolicy(lambda obs: {"agent_0": np.zeros(2)}), [0])
    with pytest.raises(ValueError, match="must return a dict"):
        rollout(env, DictPolicy(lambda obs: np.zeros((4, 2))), [0])
    with pytest.raises(ValueError, match="exceeds the action space"):
        rollout(env, lambda obs: np.full((*obs.shape[:2], 2), 1e6), [0])
    with pytest.raises(ValueError, match="formation env or an EnvConfig"):
        rollout("distance", lambda obs: obs, [0])
    with pytest.raises(ValueError, match="callable"):
        as_batch_policy(3)
    with pytest.raises(ValueError, match="at least one seed"):
        rollout(env, lambda obs: obs, [])
    with pytest.raises(ValueError, match="max_batch"):
        rollout(env, lambda obs: obs, [0], max_batch=0)


def test_initial_positions_fix_every_start():
    env = make_env("displacement", "paper", None, max_steps=10)
    q0 = env.unwrapped.config.initial_positions + 0.1
    pol = load_policy("baseline", env)
    (a, b) = rollout(env, pol, [0, 1], initial_positions=q0, record_states=True)
    np.testing.assert_array_equal(a.positions[0], q0)
    np.testing.assert_array_equal(a.positions, b.positions)
    (ref,) = lockstep(
        [make_env("displacement", "paper", None, max_steps=10)],
        pol,
        [0],
        record_states=True,
        options={"initial_positions": q0},
    )
    np.testing.assert_array_equal(np.asarray(ref.positions), a.positions)


@pytest.mark.parametrize("centralised", [False, True])
def test_batched_equals_lockstep_for_a_trained_run_policy(tmp_path, centralised):
    """A train.py policy (here: the untrained model of a run, the same object a saved run
    loads as) through its batch method, local and centralised."""
    pytest.importorskip("stable_baselines3")
    torch = pytest.importorskip("torch")
    from formation_rl.config import TrainConfig
    from formation_rl.policy import live_policy
    from formation_rl.trainer import action_map_of, make_model, make_train_env

    torch.set_num_threads(1)
    cfg = TrainConfig(
        task="distance",
        conditions="hard",
        n_envs=2,
        timesteps=64,
        centralised=centralised,
        hparams={"n_steps": 32, "batch_size": 64},
        env_kwargs={"max_steps": 30},
    )
    venv = make_train_env(cfg)
    amap, controller = action_map_of(venv)
    policy = live_policy(make_model(cfg, venv, tmp_path), venv, amap, controller, centralised)
    policy.vecnorm.training = False
    seeds = list(range(6))
    envs = [make_env("distance", None, "hard", max_steps=30) for _ in seeds]
    ref = lockstep(envs, policy, seeds)
    new = rollout(envs[0], policy, seeds)
    assert [episode_metrics(t) for t in ref] == [episode_metrics(t) for t in new]


def test_every_env_form_and_a_config_give_the_same_episodes():
    import gymnasium as gym

    from formation_envs.config import make_config
    from formation_envs.sb3 import SharedPolicyVecEnv

    pz = make_env("distance", None, "windy", max_steps=20)
    pol = load_policy("baseline", pz)
    sources = [
        pz,
        gym.make("formation_envs/Distance-v0", conditions="windy", max_steps=20),
        SharedPolicyVecEnv("distance", 2, conditions="windy", max_steps=20),
        make_config("distance", conditions="windy", max_steps=20),
    ]
    runs = [[episode_metrics(t) for t in rollout(s, pol, [1, 2])] for s in sources]
    assert all(r == runs[0] for r in runs[1:])

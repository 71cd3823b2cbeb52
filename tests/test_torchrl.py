"""formation_envs.torchrl.TorchRLFormationEnv: TorchRL specs, resets, seeding and episode ends.

The reference for every number is the single PettingZoo env (``<task>_v0.parallel_env``): copy
k of the batched TorchRL env, seeded with ``seed + k`` and given the same actions, must produce
exactly its observations, rewards (as float32), flags and infos. Skipped without torchrl.
"""

from __future__ import annotations

import importlib
import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")


def test_import_formation_envs_does_not_import_torch():
    code = (
        "import sys, gymnasium, formation_envs, formation_envs.distance_v0\n"
        "gymnasium.make('formation_envs/Distance-v0')\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'torchrl')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


pytest.importorskip("torchrl")
pytest.importorskip("tensordict")

from torchrl.envs.utils import check_env_specs  # noqa: E402

from formation_envs import TASK_MODULES  # noqa: E402
from formation_envs.torchrl import GROUP, TorchRLFormationEnv  # noqa: E402

#: Conditions exercised beyond the nominal one: every perturbation at once, and a removed agent.
CONDITIONS = {
    "nominal": {},
    "hard": {"conditions": "hard"},
    "removed": {"failure": {"agent": 1, "time": 0.05, "mode": "removed"}},
}


def single_env(task: str, **kwargs):
    return importlib.import_module(TASK_MODULES[task]).parallel_env(**kwargs)


def obs_of(td, k: int) -> np.ndarray:
    return td[GROUP, "observation"][k].numpy()


@pytest.mark.parametrize("cond", list(CONDITIONS))
def test_check_env_specs(task_name, cond):
    env = TorchRLFormationEnv(task_name, 3, max_steps=4, **CONDITIONS[cond])
    check_env_specs(env, seed=0, break_when_any_done="both")  # 3 steps: crosses an episode end


def test_specs_follow_torchrl_multi_agent_layout():
    env = TorchRLFormationEnv("bearing", 5, max_force=7.0)
    n, d, s = env.n_agents, env.config.dim, env.layout.size
    assert env.batch_size == torch.Size([5])
    assert env.action_keys == [(GROUP, "action")]
    assert env.reward_keys == [(GROUP, "reward")]
    assert set(env.done_keys) == {
        *("done", "terminated", "truncated"),
        *((GROUP, k) for k in ("done", "terminated", "truncated")),
    }
    spec = env.full_action_spec[GROUP, "action"]
    assert spec.shape == (5, n, d) and spec.dtype == torch.float32
    assert torch.all(spec.space.low == -7.0) and torch.all(spec.space.high == 7.0)
    obs = env.full_observation_spec
    assert obs[GROUP].shape == (5, n)
    assert obs[GROUP, "observation"].shape == (5, n, s)
    assert obs["state"].shape == (5, 2 * n * d)
    assert env.full_reward_spec[GROUP, "reward"].shape == (5, n, 1)
    assert env.full_done_spec[GROUP, "terminated"].shape == (5, n, 1)
    assert env.full_done_spec["truncated"].shape == (5, 1)


def test_normalized_actions_pass_check_env_specs(task_name):
    """``normalize_actions=True``: the spec's bound is 1 and a full-scale action is accepted."""
    env = TorchRLFormationEnv(task_name, 2, max_steps=4, normalize_actions=True)
    spec = env.full_action_spec[GROUP, "action"]
    assert torch.all(spec.space.low == -1.0) and torch.all(spec.space.high == 1.0)
    check_env_specs(env, seed=0, break_when_any_done="both")
    td = env.reset()
    td[GROUP, "action"] = torch.ones(spec.shape)
    effort = env.step(td)["next", "info", "control_effort"]  # Σ_i |u_i|², u = a · max_force
    n, d = env.n_agents, env.config.dim
    torch.testing.assert_close(effort, torch.full((2, 1), n * d * 10.0**2, dtype=torch.float64))
    td[GROUP, "action"] = torch.full(spec.shape, 1.5)
    with pytest.raises(ValueError, match="exceeds the action space bound"):
        env.step(td)


def test_normalized_actions_scale_to_the_single_env_forces():
    """Copy k with a ∈ [−1, 1] equals the single env driven by the same a (u = a · max_force)."""
    kwargs = {"max_steps": 5, "normalize_actions": True, "max_force": 4.0}
    env = TorchRLFormationEnv("distance", 2, seed=7, **kwargs)
    torch.manual_seed(3)
    td = env.rollout(4, break_when_any_done=False)
    actions = td[GROUP, "action"].numpy().astype(float)
    assert np.abs(actions).max() <= 1.0
    for k in range(2):
        ref = replay("distance", 7 + k, actions[k], **kwargs)
        for t, r in enumerate(ref):
            np.testing.assert_array_equal(
                td[k, t]["next", GROUP, "observation"].numpy(), r["next_obs"]
            )
            effort = float(td[k, t]["next", "info", "control_effort"])
            assert effort == r["info"]["control_effort"]
            np.testing.assert_allclose(effort, ((4.0 * actions[k, t]) ** 2).sum(), rtol=1e-12)


def test_render_rgb_array_frames_one_copy():
    pytest.importorskip("matplotlib")
    env = TorchRLFormationEnv("bearing", 3, seed=0, max_steps=5)
    env.rollout(2)
    frame = env.render(mode="rgb_array", env_index=2)
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.std() > 0  # something is drawn
    assert not np.array_equal(frame, env.render(mode="rgb_array", env_index=0))
    with pytest.raises(ValueError, match="env_index must be in"):
        env.render(env_index=3)
    with pytest.raises(ValueError, match="rgb_array' only"):
        env.render(mode="human")
    env.close()


def replay(task: str, seed: int, actions: np.ndarray, **kwargs) -> list[dict]:
    """The single env driven by ``actions`` (T, N, d), reset with ``seed`` and again (no seed)
    after each episode end, as a collector resets a finished copy; one record per step."""
    env = single_env(task, **kwargs)
    obs, _ = env.reset(seed=seed)
    agents = env.possible_agents

    def stacked(obs: dict) -> np.ndarray:  # a removed agent's row: the engine's masked one
        rows = env.unwrapped.engine.last_obs[0]
        return np.stack([obs.get(x, rows[i]) for i, x in enumerate(agents)])

    out = []
    for a in actions:
        live = list(env.agents)
        rec = {"obs": stacked(obs), "state": env.state()}
        obs, rew, term, trunc, info = env.step({x: a[i] for i, x in enumerate(agents) if x in live})
        first = live[0]
        rec |= {
            "next_obs": stacked(obs),
            "reward": rew[first],
            "terminated": term[first],
            "truncated": trunc[first],
            "info": info[first],
            "next_state": env.state(),
            "alive": env.unwrapped.engine.alive[0].copy(),
        }
        out.append(rec)
        if not env.agents:
            obs, _ = env.reset()
    return out


@pytest.mark.parametrize("cond", list(CONDITIONS))
def test_copy_k_equals_single_env_with_seed_plus_k(task_name, cond):
    kwargs = {"max_steps": 4, **CONDITIONS[cond]}
    seed, b, steps = 11, 3, 10  # 10 steps over 4-step episodes: two automatic resets per copy
    env = TorchRLFormationEnv(task_name, b, seed=seed, **kwargs)
    torch.manual_seed(0)
    td = env.rollout(steps, break_when_any_done=False)
    actions = td[GROUP, "action"].numpy().astype(float)
    fails = env.config.conditions.fails
    for k in range(b):
        ref = replay(task_name, seed + k, actions[k], **kwargs)
        for t, r in enumerate(ref):
            row, nxt = td[k, t], td[k, t]["next"]
            np.testing.assert_array_equal(row[GROUP, "observation"].numpy(), r["obs"])
            np.testing.assert_array_equal(row["state"].numpy(), r["state"])
            np.testing.assert_array_equal(nxt[GROUP, "observation"].numpy(), r["next_obs"])
            np.testing.assert_array_equal(nxt["state"].numpy(), r["next_state"])
            rewards = nxt[GROUP, "reward"].numpy()
            assert np.all(rewards == np.float32(r["reward"])), (k, t)
            assert bool(nxt["terminated"]) == r["terminated"], (k, t)
            assert bool(nxt["truncated"]) == r["truncated"], (k, t)
            for key in ("hamiltonian", "formation_error", "control_effort"):
                assert float(nxt["info", key]) == r["info"][key], (k, t, key)
            if fails:
                np.testing.assert_array_equal(nxt[GROUP, "mask"].numpy(), r["alive"])


def test_partial_reset_resets_only_the_masked_copies():
    seed, b, max_steps = 5, 3, 6
    env = TorchRLFormationEnv("distance", b, seed=seed, max_steps=max_steps)
    td = env.reset()
    zero = torch.zeros(env.full_action_spec[GROUP, "action"].shape)
    for _ in range(2):
        td[GROUP, "action"] = zero
        td = env.step(td)["next"].clone()
    before = env.positions
    reset = td.clone()  # TorchRL's contract: the input holds the data of the copies kept
    reset["_reset"] = torch.tensor([[True], [False], [True]])
    out = env.reset(reset)
    for k in (0, 2):  # the next start of copy k's stream: the single env's second episode
        single = single_env("distance", max_steps=max_steps)
        single.reset(seed=seed + k)
        second, _ = single.reset()
        np.testing.assert_array_equal(obs_of(out, k), np.stack(list(second.values())))
    np.testing.assert_array_equal(obs_of(out, 1), obs_of(td, 1))
    np.testing.assert_array_equal(env.positions[1], before[1])
    assert not env.positions[0].tolist() == before[0].tolist()
    # copy 1 keeps its clock: it is truncated 4 steps later, the reset copies 6 steps later
    flags = []
    for _ in range(max_steps):
        out[GROUP, "action"] = zero
        stepped, out = env.step_and_maybe_reset(out)  # copy 1 restarts after its end
        flags.append(stepped["next", "truncated"].squeeze(-1).tolist())
    assert flags[3] == [False, True, False] and flags[5] == [True, False, True]
    assert env.engine.steps.tolist() == [0, 2, 0]  # ended at 6, 4 steps: all were reset
    out[GROUP, "action"] = zero
    out = env.step(out)["next"].clone()
    reset = out.clone()  # the group-level reset key works too
    reset[GROUP, "_reset"] = torch.tensor([False, True, False])[:, None, None].expand(b, 4, 1)
    env.reset(reset)
    assert env.engine.steps.tolist() == [1, 0, 1]


def test_random_policy_rollout_with_automatic_resets():
    b, steps, max_steps = 8, 30, 7
    env = TorchRLFormationEnv("angle", b, seed=3, max_steps=max_steps)
    torch.manual_seed(1)
    td = env.rollout(steps, break_when_any_done=False)
    n, s = env.n_agents, env.layout.size
    assert td.batch_size == torch.Size([b, steps])
    assert td[GROUP, "observation"].shape == (b, steps, n, s)
    assert torch.isfinite(td["next", GROUP, "observation"]).all()
    truncated = td["next", "truncated"].squeeze(-1)
    expected = (torch.arange(steps) + 1) % max_steps == 0
    assert torch.equal(truncated, expected.expand(b, steps))
    assert not td["next", "terminated"].any()
    assert torch.equal(td["next", "done"], td["next", "truncated"])
    # after each end the next step starts from a reset copy: step counter 0, a new start
    obs = td[GROUP, "observation"]
    for t in torch.nonzero(expected[:-1]).squeeze(-1).tolist():
        assert not torch.equal(obs[:, t + 1], td["next", GROUP, "observation"][:, t])
    # the reward is −dt (H^cl + w Σ|u|²) of the step's infos, the same for every agent
    cfg = env.config
    info = td["next", "info"]
    expect = -cfg.dt * (info["hamiltonian"] + cfg.effort_weight * info["control_effort"])
    rewards = td["next", GROUP, "reward"]
    assert torch.equal(rewards, rewards[:, :, :1].expand_as(rewards))
    torch.testing.assert_close(rewards[:, :, 0].double(), expect, rtol=1e-6, atol=0)
    u = td[GROUP, "action"].double()
    torch.testing.assert_close(info["control_effort"].squeeze(-1), (u * u).sum((-1, -2)))


def test_termination_flags_of_one_copy_and_truncation_of_all():
    """Copy 0's constraint partners are driven onto each other; the others hold still."""
    b = 3
    env = TorchRLFormationEnv("distance", b, preset="paper", max_steps=300, max_force=100)
    c = env.config.formation.constraints[0]
    i, j = c.tail, c.head
    td = env.reset()
    for _ in range(300):
        q, v = env.positions[0], env.velocities[0]
        force = np.zeros((b, env.n_agents, env.config.dim), dtype=np.float32)
        force[0, i] = np.clip(40.0 * (q[j] - q[i]) - 12.0 * v[i], -90, 90)
        force[0, j] = np.clip(40.0 * (q[i] - q[j]) - 12.0 * v[j], -90, 90)
        td[GROUP, "action"] = torch.from_numpy(force)
        nxt = env.step(td)["next"]
        if nxt["done"].any():
            break
        td = nxt.clone()
    else:
        raise AssertionError("the partners never met")
    assert nxt["terminated"].squeeze(-1).tolist() == [True, False, False]
    assert not nxt["truncated"].any()
    assert torch.equal(nxt["done"], nxt["terminated"])
    group = nxt[GROUP]
    for key in ("done", "terminated", "truncated"):  # every agent of a copy ends with it
        assert torch.equal(group[key], nxt[key][:, None, :].expand(b, env.n_agents, 1))
    assert nxt["info", "min_constraint_distance"][0].item() < env.config.collision_radius
    # held still, the other copies reach the time limit: truncated, not terminated
    zero = torch.zeros(b, env.n_agents, env.config.dim)
    for _ in range(300 - int(env.engine.steps[1])):
        td = nxt.clone()
        td[GROUP, "action"] = zero
        nxt = env.step(td)["next"]
    assert nxt["truncated"].squeeze(-1).tolist()[1:] == [True, True]
    assert not nxt["terminated"][1:].any()


def test_saturated_applied_force_matches_the_single_env():
    kwargs = {"conditions": "saturated", "max_steps": 5}
    env = TorchRLFormationEnv("displacement", 2, seed=4, **kwargs)
    torch.manual_seed(2)
    td = env.rollout(3, break_when_any_done=False)
    actions = td[GROUP, "action"].numpy()
    for k in range(2):
        single = single_env("displacement", **kwargs)
        single.reset(seed=4 + k)
        for t in range(3):
            act = {a: actions[k, t, i] for i, a in enumerate(single.possible_agents)}
            _, _, _, _, info = single.step(act)
            applied = np.stack([info[a]["applied_force"] for a in single.possible_agents])
            got = td[k, t]["next", GROUP, "info", "applied_force"].numpy()
            np.testing.assert_array_equal(got, applied.astype(np.float32))
            sat = [info[a]["saturated"] for a in single.possible_agents]
            assert td[k, t]["next", GROUP, "info", "saturated"].squeeze(-1).tolist() == sat


def test_returned_tensors_are_not_changed_by_later_steps_or_resets():
    env = TorchRLFormationEnv("heterogeneous", 2, seed=0, max_steps=2)
    td = env.rand_action(env.reset())
    first = env.step(td)["next"].clone()
    kept = first.clone()
    for _ in range(3):
        td = env.rand_action(td)
        _, td = env.step_and_maybe_reset(td)
    assert (first == kept).all()


def test_seed_then_reset_is_reproducible():
    env = TorchRLFormationEnv("bearing", 4)
    env.set_seed(123)
    a = env.reset()[GROUP, "observation"].clone()
    b = env.reset()[GROUP, "observation"].clone()
    env.set_seed(123)
    c = env.reset()[GROUP, "observation"]
    assert torch.equal(a, c) and not torch.equal(a, b)
    assert not torch.equal(a[0], a[1])  # each copy has its own stream (seed + k)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_envs": 0}, "num_envs must be a positive integer"),
        ({"num_envs": True}, "num_envs must be a positive integer"),
        ({"num_envs": 2, "render_mode": "human"}, "takes no render_mode"),
        ({"num_envs": 2, "seed": -1}, "seed must be an integer in \\[0, 2\\*\\*32\\)"),
        ({"num_envs": 2, "dt": 0.0}, "dt must be a finite number"),
        ({"num_envs": 2, "local_reward": 1.5}, "local_reward must be a number in \\[0, 1\\]"),
    ],
)
def test_bad_arguments_raise_naming_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TorchRLFormationEnv("distance", **kwargs)


def test_bad_actions_and_reset_arguments_raise():
    env = TorchRLFormationEnv("distance", 2, seed=0)
    td = env.reset()
    force = torch.zeros(env.full_action_spec[GROUP, "action"].shape)
    force[1, 2, 0] = 2 * env.config.max_force
    td[GROUP, "action"] = force
    with pytest.raises(ValueError, match=r"agent_2 \(copy 1\).*exceeds the action space"):
        env.step(td)
    force[1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="not finite"):
        env.step(td)
    with pytest.raises(ValueError, match="unknown reset arguments"):
        env.reset(initial_position=np.zeros((4, 2)))


def test_benchmark_script_prints_both_rates_and_their_ratio(capsys):
    path = Path(__file__).resolve().parents[1] / "scripts" / "torchrl_benchmark.py"
    spec = importlib.util.spec_from_file_location("torchrl_benchmark", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    rates = module.main(["--num-envs", "8", "--seconds", "0.05", "--repeats", "1"])
    assert list(rates) == [
        "PettingZooWrapper(distance_v0.parallel_env())",
        "TorchRLFormationEnv(num_envs=8)",
    ]
    assert all(r > 0 for r in rates.values())
    out = capsys.readouterr().out
    assert "formation-steps/s" in out and "agent-steps/s" in out and "÷ wrapper" in out


def test_torchrl_gym_env_route_works_with_frame_skip():
    """``GymEnv("formation_envs/<Task>-v0")``: TorchRL's own route through gymnasium, its
    ``frameskip`` dropped by the entry point and applied by the wrapper."""
    from torchrl.envs import GymEnv

    env = GymEnv("formation_envs/Distance-v0", max_steps=5, normalize_actions=True)
    check_env_specs(env, seed=0)
    assert torch.all(env.full_action_spec["action"].space.high == 1.0)
    td = env.rollout(7, break_when_any_done=False)
    assert td["next", "truncated"].squeeze(-1).tolist() == [False] * 4 + [True, False, False]
    skipping = GymEnv("formation_envs/Distance-v0", frame_skip=2, max_steps=6)
    td = skipping.rollout(4, break_when_any_done=False)
    assert td["next", "truncated"].squeeze(-1).tolist() == [False, False, True, False]


def test_n_agents_formation_passes_check_env_specs():
    env = TorchRLFormationEnv("heterogeneous", 2, n_agents=6, dim=3, max_steps=3)
    assert env.n_agents == 6 and env.full_action_spec[GROUP, "action"].shape == (2, 6, 3)
    assert env.group_map == {GROUP: [f"agent_{i}" for i in range(6)]}
    check_env_specs(env, seed=0)


def test_local_reward_is_the_parameter_sharing_envs_per_agent_reward():
    """local_reward=β gives each agent the reward SharedPolicyVecEnv(local_reward=β) gives it
    (the same seeds and actions), averaging over the agents to the team reward."""
    pytest.importorskip("stable_baselines3")
    from formation_envs.sb3 import SharedPolicyVecEnv

    kw = {"conditions": "hard", "normalize_actions": True, "max_steps": 30}
    env = TorchRLFormationEnv("heterogeneous", 3, seed=7, local_reward=0.5, **kw)
    team = TorchRLFormationEnv("heterogeneous", 3, seed=7, **kw)
    shared = SharedPolicyVecEnv("heterogeneous", 3, local_reward=0.5, **kw)
    shared.seed(7)
    shared.reset()
    env.reset(), team.reset()
    rng = np.random.default_rng(0)
    n = env.n_agents
    for _ in range(12):
        a = rng.uniform(-1.0, 1.0, (3, n, 2)).astype(np.float32)
        td = env.rand_action()
        td[GROUP, "action"] = torch.from_numpy(a)
        r = env.step(td)["next", GROUP, "reward"][..., 0].numpy()
        td_team = team.rand_action()
        td_team[GROUP, "action"] = torch.from_numpy(a)
        r_team = team.step(td_team)["next", GROUP, "reward"][..., 0].numpy()
        shared.step_async(a.reshape(3 * n, 2))
        _, r_shared, _, _ = shared.step_wait()
        np.testing.assert_array_equal(r, r_shared.reshape(3, n).astype(np.float32))
        np.testing.assert_allclose(r.mean(axis=1), r_team[:, 0], rtol=1e-5, atol=1e-7)
        assert np.ptp(r, axis=1).max() > 0  # the agents' rewards differ

"""formation_rl.trainer: smoke runs, logging, seeding, resume, truncation bootstrapping."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from rl_helpers import MAX_STEPS  # noqa: E402

from formation_envs.env import FormationParallelEnv  # noqa: E402
from formation_rl import trainer  # noqa: E402
from formation_rl.artifacts import read_model  # noqa: E402
from formation_rl.cli import main  # noqa: E402
from formation_rl.config import ENV_SEED_STRIDE, TrainConfig  # noqa: E402
from formation_rl.policy import load_run_policy  # noqa: E402
from formation_rl.runs import latest_checkpoint, read_csv  # noqa: E402

torch.set_num_threads(1)


def _params(run_dir):
    return {k: v.clone() for k, v in read_model(run_dir / "model.pt")["params"]["policy"].items()}


def test_ppo_run_writes_everything_and_compares(ppo_run):
    out, info = ppo_run
    assert info["status"] == "done" and info["num_timesteps"] == 1024
    assert info["steps_per_second"] > 0 and info["action_map"]["bound"] == 2.0
    for name in (
        "model.pt",
        "vecnormalize.json",
        "curve.csv",
        "eval_curve.csv",
        "learning_curve.png",
        "evaluation.md",
        "evaluation.csv",
    ):
        assert (out / name).is_file(), name
    assert list((out / "tb").rglob("events.out.tfevents*")), "no TensorBoard log"
    labels = [row["policy"] for row in info["comparison"]]
    assert labels == ["paper baseline", "ppo residual"]
    assert all(row["episodes"] == 2 for row in info["comparison"])
    table = (out / "evaluation.md").read_text()
    assert "| paper baseline |" in table and "| ppo residual |" in table
    # episode statistics (VecMonitor) reach the log: one row per finished copy-episode
    rows = read_csv(out / "curve.csv")
    assert len(rows) >= 2 * (1024 // 4 // MAX_STEPS // 2)
    assert all(r["length"] == MAX_STEPS for r in rows)
    assert all(r["cost"] > 0 for r in rows)
    curve = read_csv(out / "eval_curve.csv")
    assert [r["timesteps"] for r in curve] == [512, 1024]  # checkpoint + final
    assert curve[0]["baseline_cost_mean"] > 0


@pytest.mark.parametrize(
    "algo, mode",
    [("ppo", "pure"), ("sac", "residual"), ("sac", "pure"), ("td3", "residual")],
)
def test_smoke_runs_save_and_load(tmp_path, tiny_train, algo, mode):
    out = tmp_path / f"{algo}-{mode}"
    info = tiny_train(out, "--mode", mode, algo=algo, timesteps=512)
    assert info["status"] == "done" and info["num_timesteps"] >= 512
    assert info["hyperparameters"]["algorithm"]["buffer_size" if algo != "ppo" else "n_steps"]
    policy = load_run_policy(out)
    assert policy.action_map.mode == mode
    import stable_baselines3

    assert isinstance(policy.model, getattr(stable_baselines3, algo.upper()))
    env = FormationParallelEnv("displacement", conditions="hard", max_steps=MAX_STEPS)
    obs, _ = env.reset(seed=0)
    u = policy(obs)
    assert all(np.abs(v).max() <= 2.0 for v in u.values())
    env.step(u)


def test_td3_explores_with_the_registry_noise(tmp_path):
    """TD3's ``action_noise`` σ becomes SB3's NormalActionNoise on the unit action."""
    cfg = TrainConfig(task="displacement", conditions=None, algo="td3", timesteps=256, n_envs=2)
    model = trainer.make_model(cfg, trainer.make_train_env(cfg), tmp_path)
    np.testing.assert_array_equal(model.action_noise._sigma, np.full(2, 0.1))
    quiet = TrainConfig(**{**cfg.__dict__, "hparams": {"action_noise": 0.0}})
    assert trainer.make_model(quiet, trainer.make_train_env(quiet), tmp_path).action_noise is None


def test_centralised_route(tmp_path, tiny_train):
    out = tmp_path / "central"
    info = tiny_train(out, "--centralised", "--augment", "--hp", "batch_size=128", timesteps=256)
    assert info["config"]["centralised"] and info["status"] == "done"
    assert info["action_map"]["augment"]
    policy = load_run_policy(out)
    # the joint observation: N blocks [o_i, u^base_i]
    assert policy.model.observation_space.shape == (4 * (policy.obs_size + 2),)
    env = FormationParallelEnv("displacement", conditions="hard", max_steps=MAX_STEPS)
    obs, _ = env.reset(seed=1)
    stacked = np.stack([obs[a] for a in env.possible_agents])
    assert policy.batch(stacked[None].repeat(3, 0)).shape == (3, 4, 2)
    env.step(policy(obs))


def test_same_seed_same_parameters(tmp_path, tiny_train):
    a = tiny_train(tmp_path / "a", "--seed", "3", timesteps=512)
    b = tiny_train(tmp_path / "b", "--seed", "3", timesteps=512)
    tiny_train(tmp_path / "c", "--seed", "4", timesteps=512)
    assert a["num_timesteps"] == b["num_timesteps"] == 512
    pa, pb, pc = (_params(tmp_path / k) for k in "abc")
    assert all(torch.equal(pa[k], pb[k]) for k in pa)
    assert not all(torch.equal(pa[k], pc[k]) for k in pa)


def test_resume_continues_the_step_count(tmp_path, tiny_train):
    out = tmp_path / "killed"
    info = tiny_train(out, "--checkpoint-every", "512", "--stop-after", "1100", timesteps=2048)
    assert info["status"] == "running"
    ckpt = latest_checkpoint(out)
    state = json.loads((ckpt / "state.json").read_text())
    assert state["num_timesteps"] == 1024  # the newest rollout boundary before the kill
    assert not (out / "model.pt").exists()
    logged = read_csv(out / "curve.csv")
    assert logged and max(r["timesteps"] for r in logged) <= 1024
    info = main(["--resume", str(out), "--no-progress", "--no-eval"])
    assert info["status"] == "done" and info["num_timesteps"] == 2048
    assert info["train_seconds"] > state["train_seconds"]
    curve = read_csv(out / "eval_curve.csv")
    assert [r["timesteps"] for r in curve] == [512, 1024, 1536, 2048]
    rows = read_csv(out / "curve.csv")
    assert max(r["timesteps"] for r in rows) > 1024
    assert len(list((out / "tb").iterdir())) == 1  # TensorBoard continues the same run


def test_overwrite_replaces_the_old_run(tmp_path, tiny_train):
    out = tmp_path / "again"
    tiny_train(out, "--seed", "1", timesteps=512)
    (out / "notes.txt").write_text("mine")
    info = tiny_train(out, "--seed", "2", "--overwrite", timesteps=512)
    assert info["config"]["seed"] == 2 and info["status"] == "done"
    assert len(list((out / "tb").iterdir())) == 1  # the old TensorBoard run is gone
    assert (out / "notes.txt").read_text() == "mine"  # files a run does not write are kept


class _Spy:
    """Records what the model receives from the train env (rewards copied: SB3 edits them)."""

    def __new__(cls, venv):
        from stable_baselines3.common.vec_env import VecEnvWrapper

        class Spy(VecEnvWrapper):
            def __init__(self, v):
                super().__init__(v)
                self.log = []

            def reset(self):
                return self.venv.reset()

            def step_wait(self):
                obs, rew, dones, infos = self.venv.step_wait()
                self.log.append((rew.copy(), dones.copy(), [dict(i) for i in infos]))
                return obs, rew, dones, infos

        return Spy(venv)


@pytest.mark.parametrize("centralised", [False, True])
def test_truncations_are_bootstrapped(tmp_path, centralised):
    """At a time-limit end PPO's reward is r + γ V(terminal obs), i.e. not a termination."""
    cfg = TrainConfig(
        task="displacement",
        conditions=None,
        timesteps=512,
        n_envs=2,
        centralised=centralised,
        env_kwargs={"max_steps": 5},
        hparams={"n_steps": 12, "batch_size": 24},
    )
    spy = _Spy(trainer.make_train_env(cfg))
    model = trainer.make_model(cfg, spy, tmp_path)
    _, callback = model._setup_learn(10_000, None)
    callback.on_training_start(locals(), globals())
    model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
    truncations = 0
    for t, (rew, dones, infos) in enumerate(spy.log):
        buf = model.rollout_buffer.rewards[t]
        for k in range(len(rew)):
            if dones[k]:
                assert infos[k]["TimeLimit.truncated"] is True
                term = model.policy.obs_to_tensor(infos[k]["terminal_observation"])[0]
                with torch.no_grad():
                    v = model.policy.predict_values(term)[0].item()
                assert buf[k] == pytest.approx(rew[k] + model.gamma * v, rel=1e-5, abs=1e-6)
                truncations += 1
            else:
                assert buf[k] == pytest.approx(rew[k])
    assert truncations >= 2 * (12 // 5)


def test_sac_stores_time_limits_as_timeouts(tmp_path):
    cfg = TrainConfig(
        task="displacement",
        conditions=None,
        algo="sac",
        timesteps=256,
        n_envs=2,
        env_kwargs={"max_steps": MAX_STEPS},
        hparams={"learning_starts": 128, "batch_size": 64},
    )
    venv = trainer.make_train_env(cfg)
    model = trainer.make_model(cfg, venv, tmp_path)
    model.learn(200)
    buf = model.replay_buffer
    n = buf.pos
    assert buf.dones[:n].sum() > 0
    np.testing.assert_array_equal(buf.timeouts[:n], buf.dones[:n])  # all ends: time limits


@pytest.mark.parametrize("centralised", [False, True])
def test_every_copy_gets_a_distinct_seeded_start(centralised):
    cfg = TrainConfig(  # copies starting together: each at its seeded start
        task="bearing", conditions="hard", seed=2, n_envs=4, centralised=centralised, stagger=False
    )
    venv = trainer.make_train_env(cfg)
    trainer.seed_envs(venv, cfg, cfg.seed)
    venv.reset()
    base = venv.unwrapped
    q = base.positions if not centralised else np.stack([e.unwrapped.positions for e in base.envs])
    assert q.shape == (4, 4, 2)
    flat = q.reshape(4, -1)
    assert len({tuple(np.round(r, 12)) for r in flat}) == 4
    for c in range(4):  # copy c ↔ a single env reset with ENV_SEED_STRIDE · seed + c
        single = FormationParallelEnv("bearing", conditions="hard")
        single.reset(seed=ENV_SEED_STRIDE * 2 + c)
        np.testing.assert_array_equal(single.positions, q[c])


def test_logged_episodes_are_the_formations_also_with_per_agent_rewards():
    cfg = TrainConfig(
        task="distance", n_envs=2, local_reward=0.5, stagger=False, env_kwargs={"max_steps": 10}
    )
    venv = trainer.make_base_env(cfg)
    venv.seed(0)
    venv.reset()
    n = venv.unwrapped.n_agents
    team = agent0 = 0.0
    for _ in range(10):
        venv.step_async(np.zeros((venv.num_envs, 2), dtype=np.float32))
        _, rewards, dones, infos = venv.step_wait()
        team += rewards[:n].mean()
        agent0 += rewards[0]
    assert dones.all() and abs(agent0 - team) > 1e-6 * abs(team)  # the agents' rewards differ
    assert np.isclose(infos[0]["episode"]["r"], team, rtol=1e-12)  # the formation's return
    assert all("episode" not in infos[k] for k in range(1, n))  # one entry per formation
    venv.close()


def test_torch_threads_are_set_and_recorded(tmp_path, tiny_train):
    try:
        info = tiny_train(tmp_path / "two", "--torch-threads", "2", timesteps=512)
        assert info["torch_threads"] == 2 == torch.get_num_threads()
    finally:
        torch.set_num_threads(1)
    with pytest.raises(ValueError, match="--torch-threads must be a positive integer"):
        trainer.run(TrainConfig(timesteps=8), tmp_path / "x", torch_threads=0)
    assert not (tmp_path / "x").exists()

"""train.py: smoke runs, save/load, resume, seeding, truncation bootstrapping, logging."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

import train  # noqa: E402
from baselines import PassivityController  # noqa: E402
from baselines.evaluate import load_policy  # noqa: E402
from baselines.evaluate import main as evaluate_main  # noqa: E402
from baselines.rl import latest_checkpoint, load_run_policy, read_run  # noqa: E402
from formation_envs.env import FormationParallelEnv  # noqa: E402

torch.set_num_threads(1)

MAX_STEPS = 20  # short episodes: several ends (truncations) inside a tiny budget
TINY = [
    "--n-envs",
    "2",
    "--max-steps",
    str(MAX_STEPS),
    "--no-progress",
    "--eval-episodes",
    "2",
    "--curve-episodes",
    "2",
]
# 2 copies × 4 agents × 64 steps = 512 agent-steps per PPO rollout
PPO_HP = ["--hp", "n_steps=64", "--hp", "batch_size=256", "--hp", "n_epochs=2"]
SAC_HP = ["--hp", "learning_starts=128", "--hp", "batch_size=64", "--hp", "buffer_size=5000"]


def _train(out, *extra, algo="ppo", timesteps=1024, evaluate=False):
    hp = PPO_HP if algo == "ppo" else SAC_HP
    args = [
        "--task",
        "displacement",
        "--conditions",
        "hard",
        "--algo",
        algo,
        "--timesteps",
        str(timesteps),
        "--out",
        str(out),
        *TINY,
        *hp,
        *extra,
    ]
    if not evaluate:
        args.append("--no-eval")
    return train.main(args)


def _params(run_dir):
    model = train.algo_class(read_run(run_dir)["config"]["algo"]).load(
        str(run_dir / "model.zip"), device="cpu"
    )
    return {k: v.clone() for k, v in model.policy.state_dict().items()}


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "ppo"
    info = _train(out, "--checkpoint-every", "512", evaluate=True)
    return out, info


def test_main_job_defaults():
    cfg = train.config_from_args(train.parse_args([]))
    assert (cfg.task, cfg.conditions, cfg.algo, cfg.mode) == ("distance", "hard", "ppo", "residual")
    assert cfg.timesteps == train.MAIN_TIMESTEPS and not cfg.centralised
    assert cfg.eval_episodes >= 20
    assert str(train.default_out(cfg)) == "runs/distance-hard-ppo-residual-seed0"


def test_ppo_run_writes_everything_and_compares(ppo_run, capsys):
    out, info = ppo_run
    assert info["status"] == "done" and info["num_timesteps"] == 1024
    assert info["steps_per_second"] > 0 and info["action_map"]["bound"] == 2.0
    for name in (
        "model.zip",
        "vecnormalize.pkl",
        "curve.csv",
        "eval_curve.csv",
        "learning_curve.png",
        "evaluation.md",
        "evaluation.csv",
    ):
        assert (out / name).is_file(), name
    assert list((out / "tb").rglob("events.out.tfevents*")), "no TensorBoard log"
    labels = [row["policy"] for row in info["comparison"]]
    assert labels == ["baseline", "ppo residual"]
    assert all(row["episodes"] == 2 for row in info["comparison"])
    table = (out / "evaluation.md").read_text()
    assert "| baseline |" in table and "| ppo residual |" in table
    # episode statistics (VecMonitor) reach the log: one row per finished copy-episode
    rows = train.read_csv(out / "curve.csv")
    assert len(rows) >= 2 * (1024 // 4 // MAX_STEPS // 2)
    assert all(r["length"] == MAX_STEPS for r in rows)
    assert all(r["cost"] > 0 for r in rows)
    curve = train.read_csv(out / "eval_curve.csv")
    assert [r["timesteps"] for r in curve] == [512, 1024]  # checkpoint + final
    assert curve[0]["baseline_cost_mean"] > 0


def test_saved_run_round_trips_and_loads_in_evaluate(ppo_run, capsys):
    out, _ = ppo_run
    cfg = train.TrainConfig.from_dict(read_run(out)["config"])
    env = FormationParallelEnv("displacement", conditions="hard", max_steps=MAX_STEPS)
    policy = load_policy(str(out), env)
    # the loaded policy = the saved model on the saved statistics (training=False)
    obs, _ = env.reset(seed=3)
    stacked = np.stack([obs[a] for a in env.possible_agents])
    vn = policy.vecnorm
    assert vn.training is False
    a, _ = policy.model.predict(vn.normalize_obs(stacked.astype(np.float32)), deterministic=True)
    base = PassivityController(env, saturate=True).batch(stacked)
    expect = np.clip(base + 1.0 * np.clip(a, -1, 1), -2, 2)
    np.testing.assert_allclose(policy.batch(stacked), expect, rtol=1e-6)
    forces = policy(obs)
    assert set(forces) == set(env.possible_agents)
    env.step(forces)
    # the evaluate CLI accepts the run directory as a policy
    evaluate_main(
        [
            "--task",
            "displacement",
            "--conditions",
            "hard",
            "--policy",
            str(out),
            "--episodes",
            "2",
            "--max-steps",
            str(MAX_STEPS),
            "--no-progress",
        ]
    )
    assert "displacement" in capsys.readouterr().out
    assert cfg.task == "displacement"


def test_loading_a_run_into_the_wrong_env_is_an_error(ppo_run):
    out, _ = ppo_run
    with pytest.raises(ValueError, match="trained on the displacement task"):
        load_run_policy(out, FormationParallelEnv("distance", conditions="hard"))
    with pytest.raises(ValueError, match="force bound"):
        load_run_policy(out, FormationParallelEnv("displacement"))
    with pytest.raises(ValueError, match="not a training run directory"):
        load_run_policy(out / "tb", None)


@pytest.mark.parametrize("algo, mode", [("ppo", "pure"), ("sac", "residual"), ("sac", "pure")])
def test_smoke_runs_save_and_load(tmp_path, algo, mode):
    out = tmp_path / f"{algo}-{mode}"
    info = _train(out, "--mode", mode, algo=algo, timesteps=512)
    assert info["status"] == "done" and info["num_timesteps"] >= 512
    policy = load_run_policy(out)
    assert policy.action_map.mode == mode
    env = FormationParallelEnv("displacement", conditions="hard", max_steps=MAX_STEPS)
    obs, _ = env.reset(seed=0)
    u = policy(obs)
    assert all(np.abs(v).max() <= 2.0 for v in u.values())
    env.step(u)


def test_centralised_route(tmp_path):
    out = tmp_path / "central"
    info = _train(out, "--centralised", "--augment", "--hp", "batch_size=128", timesteps=256)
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


def test_same_seed_same_parameters(tmp_path):
    a = _train(tmp_path / "a", "--seed", "3", timesteps=512)
    b = _train(tmp_path / "b", "--seed", "3", timesteps=512)
    _train(tmp_path / "c", "--seed", "4", timesteps=512)
    assert a["num_timesteps"] == b["num_timesteps"] == 512
    pa, pb, pc = (_params(tmp_path / k) for k in "abc")
    assert all(torch.equal(pa[k], pb[k]) for k in pa)
    assert not all(torch.equal(pa[k], pc[k]) for k in pa)


def test_resume_continues_the_step_count(tmp_path):
    out = tmp_path / "killed"
    info = _train(out, "--checkpoint-every", "512", "--stop-after", "1100", timesteps=2048)
    assert info["status"] == "running"
    ckpt = latest_checkpoint(out)
    state = json.loads((ckpt / "state.json").read_text())
    assert state["num_timesteps"] == 1024  # the newest rollout boundary before the kill
    assert not (out / "model.zip").exists()
    logged = train.read_csv(out / "curve.csv")
    assert logged and max(r["timesteps"] for r in logged) <= 1024
    info = train.main(["--resume", str(out), "--no-progress", "--no-eval"])
    assert info["status"] == "done" and info["num_timesteps"] == 2048
    assert info["train_seconds"] > state["train_seconds"]
    curve = train.read_csv(out / "eval_curve.csv")
    assert [r["timesteps"] for r in curve] == [512, 1024, 1536, 2048]
    rows = train.read_csv(out / "curve.csv")
    assert max(r["timesteps"] for r in rows) > 1024
    assert len(list((out / "tb").iterdir())) == 1  # TensorBoard continues the same run


def test_resume_without_checkpoint_is_a_clear_error(tmp_path):
    out = tmp_path / "early"
    _train(out, "--stop-after", "10", timesteps=4096)
    with pytest.raises(ValueError, match="no complete checkpoint"):
        train.main(["--resume", str(out), "--no-progress", "--no-eval"])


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
    cfg = train.TrainConfig(
        task="displacement",
        conditions=None,
        timesteps=512,
        n_envs=2,
        centralised=centralised,
        env_kwargs={"max_steps": 5},
        hparams={"n_steps": 12, "batch_size": 24},
    )
    spy = _Spy(train.make_train_env(cfg))
    model = train.make_model(cfg, spy, tmp_path)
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
    cfg = train.TrainConfig(
        task="displacement",
        conditions=None,
        algo="sac",
        timesteps=256,
        n_envs=2,
        env_kwargs={"max_steps": MAX_STEPS},
        hparams={"learning_starts": 128, "batch_size": 64},
    )
    venv = train.make_train_env(cfg)
    model = train.make_model(cfg, venv, tmp_path)
    model.learn(200)
    buf = model.replay_buffer
    n = buf.pos
    assert buf.dones[:n].sum() > 0
    np.testing.assert_array_equal(buf.timeouts[:n], buf.dones[:n])  # all ends: time limits


@pytest.mark.parametrize("centralised", [False, True])
def test_every_copy_gets_a_distinct_seeded_start(centralised):
    cfg = train.TrainConfig(
        task="bearing", conditions="hard", seed=2, n_envs=4, centralised=centralised
    )
    venv = train.make_train_env(cfg)
    train.seed_envs(venv, cfg, cfg.seed)
    venv.reset()
    base = venv.unwrapped
    q = base.positions if not centralised else np.stack([e.unwrapped.positions for e in base.envs])
    assert q.shape == (4, 4, 2)
    flat = q.reshape(4, -1)
    assert len({tuple(np.round(r, 12)) for r in flat}) == 4
    for c in range(4):  # copy c ↔ a single env reset with ENV_SEED_STRIDE · seed + c
        single = FormationParallelEnv("bearing", conditions="hard")
        single.reset(seed=train.ENV_SEED_STRIDE * 2 + c)
        np.testing.assert_array_equal(single.positions, q[c])


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--n-envs", "0"], "--n-envs must be a positive integer"),
        (["--timesteps", "-5"], "--timesteps must be a positive integer"),
        (["--mode", "pure", "--augment"], "needs --mode residual"),
        (["--hp", "n_stepz=3"], "unknown --hp keys"),
        (["--task", "circle"], "unknown task"),
        (["--conditions", "stormy", "--timesteps", "8"], "unknown conditions"),
    ],
)
def test_bad_arguments_are_clear_errors(tmp_path, argv, match):
    with pytest.raises((SystemExit, ValueError), match=match):
        train.main([*argv, "--out", str(tmp_path / "x"), "--no-progress", "--no-eval"])


def test_benchmark_runs_end_to_end_reduced(tmp_path):
    """scripts/rl_benchmark.py in a reduced form: tables, curves, verdicts, analysis kept."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("rl_benchmark", "scripts/rl_benchmark.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    doc = tmp_path / "docs" / "rl_benchmark.md"
    argv = [
        "--tasks",
        "displacement",
        "--seeds",
        "0",
        "--timesteps",
        "512",
        "--episodes",
        "2",
        "--max-steps",
        str(MAX_STEPS),
        "--n-envs",
        "2",
        "--hp",
        "n_steps=64",
        "--hp",
        "batch_size=256",
        "--runs",
        str(tmp_path / "runs"),
        "--doc",
        str(doc),
    ]
    results = bench.main(argv)
    got = results["displacement/hard"]
    assert set(got) == {"baseline", "residual", "pure"}
    assert all(s["episodes"] == 2 for s in got.values())
    text = doc.read_text()
    for needle in (
        "python scripts/rl_benchmark.py --tasks displacement",
        "## Results",
        "| displacement | hard | baseline",
        "ppo residual",
        "ppo pure",
        "## Training cost",
        "steps/s",
        "### Diagnostics",
        "Goal (≥ 20%",
    ):
        assert needle in text, needle
    assert (doc.parent / "figures" / "rl_benchmark_displacement_hard.png").is_file()
    # a hand-written analysis survives regeneration; --reuse does not retrain
    doc.write_text(text.replace("_(no analysis written yet)_", "KEEP ME"))
    stamp = (tmp_path / "runs" / "displacement-hard-ppo-pure-seed0" / "model.zip").stat()
    bench.main([*argv, "--reuse", "--no-diagnostics"])
    assert "KEEP ME" in doc.read_text()
    after = (tmp_path / "runs" / "displacement-hard-ppo-pure-seed0" / "model.zip").stat()
    assert after.st_mtime_ns == stamp.st_mtime_ns

"""formation_rl.config: TrainConfig validation, env arguments, names, hyperparameters."""

from __future__ import annotations

from dataclasses import asdict

import pytest

from formation_envs.config import make_config
from formation_rl.config import TrainConfig


def test_env_args_and_name():
    cfg = TrainConfig(task="bearing", conditions=None, preset="paper", env_kwargs={"max_steps": 9})
    assert cfg.env_args == {"max_steps": 9, "preset": "paper"}
    assert cfg.name == "bearing-default-ppo-residual-seed0"
    assert (
        TrainConfig(centralised=True, seed=4).name == "distance-hard-ppo-residual-centralised-seed4"
    )
    assert TrainConfig.from_dict({"task": "angle", "unknown_key": 1}).task == "angle"


def test_hyperparameters_use_the_env_episode_and_agents():
    cfg = TrainConfig(task="distance", conditions="hard", n_envs=3)
    env = make_config("distance", conditions="hard")
    hp, _ = cfg.hyperparameters()
    assert hp["n_steps"] == env.max_steps
    assert hp["batch_size"] == max(64, env.max_steps * 3 * env.n_agents // 10)
    central, _ = TrainConfig(task="distance", n_envs=3, centralised=True).hyperparameters()
    assert central["batch_size"] == max(64, env.max_steps * 3 // 10)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"env_kwargs": {"max_steps": 0}}, "--max-steps: max_steps must be a positive integer"),
        ({"preset": "bogus"}, "--preset: unknown preset 'bogus'"),
        ({"residual_scale": -1.0}, "--residual-scale: scale must be a finite number > 0"),
        ({"residual_scale": float("inf")}, "--residual-scale"),
        ({"mode": "pure", "residual_scale": 3.0}, "--residual-scale: pure scale 3.0 N exceeds"),
        ({"hparams": {"gamma": "abc"}}, "--hp gamma"),
        ({"seed": -1}, "--seed must be an integer in \\[0, 2\\*\\*32\\)"),
        ({"checkpoint_every": 0}, "--checkpoint-every must be ≥ 1"),
        ({"n_envs": 1001}, "--n-envs must be ≤ 1000"),
        ({"algo": "dqn"}, "--algo must be one of"),
        ({"reward_clip": 0.0}, "--reward-clip must be a positive finite number"),
        ({"reward_clip": float("inf")}, "--reward-clip must be a positive finite number"),
        ({"reward_clip": "10"}, "--reward-clip must be a positive finite number"),
        ({"local_reward": 1.5}, "--local-reward: local_reward must be a number in \\[0, 1\\]"),
        ({"local_reward": float("nan")}, "--local-reward: local_reward must be a number"),
        ({"local_reward": True}, "--local-reward: local_reward must be a number"),
        ({"local_reward": 0.5, "centralised": True}, "--local-reward splits the reward"),
    ],
)
def test_bad_values_name_the_argument(kw, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(**kw)


def test_reward_clip_reaches_vecnormalize_and_old_runs_keep_theirs():
    from formation_rl import trainer
    from formation_rl.config import REWARD_CLIP

    assert TrainConfig.from_dict({"task": "bearing"}).reward_clip is None  # an old run.json
    default = trainer.make_train_env(TrainConfig(task="bearing", n_envs=1))
    wide = trainer.make_train_env(TrainConfig(task="bearing", n_envs=1, reward_clip=1000.0))
    assert (default.clip_reward, wide.clip_reward) == (REWARD_CLIP, 1000.0)
    default.close()
    wide.close()


def test_local_reward_reaches_the_shared_env_and_old_runs_keep_the_team_reward():
    from formation_rl import trainer
    from formation_rl.config import LOCAL_REWARD

    assert TrainConfig().local_reward == LOCAL_REWARD > 0
    assert TrainConfig(centralised=True).local_reward == 0.0  # one reward: nothing to split
    assert TrainConfig.from_dict({"task": "bearing"}).local_reward == 0.0  # an old run.json
    saved = TrainConfig(local_reward=0.25)
    assert TrainConfig.from_dict(asdict(saved)) == saved
    venv = trainer.make_train_env(TrainConfig(task="bearing", n_envs=1, local_reward=0.5))
    assert venv.unwrapped.local_reward == 0.5
    venv.close()


def test_staggered_copies_keep_eight_episodes_worth_of_steps_per_rollout():
    from formation_rl.config import N_ENVS, ROLLOUT_COPIES

    env = make_config("distance", conditions="hard")
    rollout = ROLLOUT_COPIES * env.max_steps * env.n_agents  # agent-steps per PPO rollout
    hp, _ = TrainConfig().hyperparameters()
    assert hp["n_steps"] * N_ENVS * env.n_agents == rollout and hp["n_steps"] < env.max_steps
    assert hp["batch_size"] == rollout // 10
    whole, _ = TrainConfig(stagger=False, n_envs=ROLLOUT_COPIES).hyperparameters()
    assert (whole["n_steps"], whole["batch_size"]) == (env.max_steps, rollout // 10)
    central = TrainConfig(centralised=True)
    assert (central.n_envs, central.stagger) == (ROLLOUT_COPIES, False)
    assert central.hyperparameters()[0]["n_steps"] == env.max_steps
    few, _ = TrainConfig(n_envs=2).hyperparameters()  # fewer copies than ROLLOUT_COPIES
    assert few["n_steps"] == env.max_steps  # never more than one episode per copy

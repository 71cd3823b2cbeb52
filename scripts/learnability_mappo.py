#!/usr/bin/env python
"""One BenchMARL MAPPO run of scripts/learnability.py, in an interpreter that has BenchMARL.

Usage: ``python scripts/learnability_mappo.py TASK CONDITIONS SEED AGENT_STEPS EPISODES OUT``.
Trains MAPPO (BenchMARL's default MAPPO and MLP configs) on the shipped task config
(``formation_envs/conf/task/formation_envs/<task>.yaml``: ±1 actions, ``reward="log"``) with the
given conditions for AGENT_STEPS agent-steps (= frames × N agents), then evaluates the
deterministic policy (the action distribution's mode) on EPISODES episodes, seeds EVAL_SEED + j,
with the honest episode cost (``baselines.rollout``), and writes ``OUT/result.json``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch
from benchmarl.algorithms import MappoConfig
from benchmarl.experiment import Experiment, ExperimentConfig
from benchmarl.models.mlp import MlpConfig
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from baselines.metrics import episode_metrics
from baselines.rollout import rollout
from formation_envs.benchmarl import FormationTask
from formation_envs.torchrl import GROUP
from formation_rl.config import EVAL_SEED

#: Formation copies stepped together, as train.py's parameter-sharing default.
N_ENVS = 32
#: Frames (formation steps of all copies) per MAPPO iteration: 8 episodes of 400 steps.
FRAMES_PER_BATCH = 3200


class TorchPolicy:
    """A BenchMARL policy as a batch policy: observations (B, N, S) → actions (B, N, d)."""

    def __init__(self, policy) -> None:
        self.policy = policy

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        td = TensorDict(
            {GROUP: TensorDict({"observation": torch.as_tensor(obs)}, batch_size=obs.shape[:2])},
            batch_size=obs.shape[:1],
        )
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            action = self.policy(td)[GROUP, "action"]
        return np.clip(action.numpy(), -1.0, 1.0)


def main(argv: list[str]) -> int:
    task_name, cond, seed, steps, episodes, out = argv
    seed, steps, episodes, out = int(seed), int(steps), int(episodes), Path(out)
    task = FormationTask[task_name.upper()].get_from_yaml()
    task.config["conditions"] = cond
    env = task.get_env_fun(1, True, 0, "cpu")()
    n_agents = env.n_agents
    cfg = ExperimentConfig.get_from_yaml()
    cfg.max_n_frames = -(-steps // n_agents)
    cfg.max_n_iters = None
    cfg.on_policy_collected_frames_per_batch = FRAMES_PER_BATCH
    cfg.on_policy_n_envs_per_worker = N_ENVS
    cfg.evaluation = False
    cfg.loggers = ["csv"]
    cfg.create_json = False
    cfg.checkpoint_interval = 0
    cfg.checkpoint_at_end = True
    cfg.save_folder = str(out)
    cfg.sampling_device = cfg.train_device = "cpu"
    experiment = Experiment(
        task=task,
        algorithm_config=MappoConfig.get_from_yaml(),
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=seed,
        config=cfg,
    )
    experiment.run()
    traces = rollout(env, TorchPolicy(experiment.policy), range(EVAL_SEED, EVAL_SEED + episodes))
    metrics = [episode_metrics(t) for t in traces]
    result = {
        "task": task_name,
        "conditions": cond,
        "seed": seed,
        "agent_steps": experiment.total_frames * n_agents,
        "episodes": [
            {"cost": m.cost, "terminated": bool(m.terminated), "success": bool(m.success)}
            for m in metrics
        ],
    }
    (out / "result.json").write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

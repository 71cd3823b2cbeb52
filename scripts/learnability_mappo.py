#!/usr/bin/env python
"""One BenchMARL MAPPO run of scripts/learnability.py, in an interpreter that has BenchMARL.

Usage: ``python scripts/learnability_mappo.py TASK CONDITIONS SEED AGENT_STEPS EPISODES OUT
[--benchmarl-defaults]``.
Trains MAPPO on the shipped task config (``formation_envs/conf/task/formation_envs/<task>.yaml``:
±1 actions, ``reward="log"``) with the given conditions for AGENT_STEPS agent-steps (= frames ×
N agents), then evaluates the deterministic policy (the action distribution's mode) on EPISODES
episodes, seeds EVAL_SEED + j, with the honest episode cost (``baselines.rollout``), and writes
``OUT/result.json``.

BenchMARL's default MAPPO and MLP configs, with the changes of :data:`SETTINGS` (unless
``--benchmarl-defaults``), each what the SB3 PPO runs of the table do: Gaussian actions that
the env transform clips to ±1 (BenchMARL's TanhNormal saturated to ±1 and its log-probability
to NaN in the default runs), normalised advantages, a near-zero initial mean action, 10 epochs
at learning rate 3e-4 and each agent's own cost share in its reward.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from benchmarl.algorithms import MappoConfig
from benchmarl.algorithms.mappo import Mappo
from benchmarl.experiment import Experiment, ExperimentConfig
from benchmarl.models.mlp import MlpConfig
from tensordict import TensorDict
from torchrl.envs.transforms import ClipTransform
from torchrl.envs.utils import ExplorationType, set_exploration_type

from baselines.metrics import episode_metrics
from baselines.rollout import rollout
from formation_envs.benchmarl import FormationTask, FormationTaskClass
from formation_envs.torchrl import GROUP
from formation_rl.config import EVAL_SEED, LOCAL_REWARD

#: Formation copies stepped together, as train.py's parameter-sharing default.
N_ENVS = 32
#: Frames (formation steps of all copies) per MAPPO iteration: 8 episodes of 400 steps.
FRAMES_PER_BATCH = 3200
#: torch's intra-op threads of a run (train.py's default): the formation copies are stepped
#: in the same process, and two runs share the 2-core machine the table was computed on.
TORCH_THREADS = 1
#: Where the runs differ from BenchMARL's default MAPPO (module docstring).
SETTINGS = {
    "use_tanh_normal": False,  # Gaussian actions, clipped to ±1 by ClipTransform
    "normalize_advantage": True,
    "last_layer_scale": 0.01,  # the policy's output layer × 0.01: mean action ≈ 0 at first
    "on_policy_n_minibatch_iters": 10,
    "lr": 3e-4,
    "local_reward": LOCAL_REWARD,  # β of the per-agent cost shares, as train.py's default
}


class ClippedTask(FormationTaskClass):
    """The formation task with the env transforms of :data:`SETTINGS`."""

    def get_env_transforms(self, env):
        return [ClipTransform(in_keys_inv=[(GROUP, "action")], low=-1.0, high=1.0)]


class NormalizedMappo(Mappo):
    """BenchMARL's MAPPO with normalised advantages (its loss hard-codes them off)."""

    def _get_loss(self, group, policy_for_loss, continuous):
        loss, flag = super()._get_loss(group, policy_for_loss, continuous)
        loss.normalize_advantage = True
        return loss, flag


@dataclass
class NormalizedMappoConfig(MappoConfig):
    """:class:`MappoConfig` whose algorithm is :class:`NormalizedMappo`."""

    @staticmethod
    def associated_class():
        return NormalizedMappo


def configure(task_name: str, cond: str, defaults: bool):
    """(task, algorithm config, experiment config) of one run, with :data:`SETTINGS` unless
    ``defaults``."""
    task = FormationTask[task_name.upper()].get_from_yaml()
    task.config["conditions"] = cond
    algorithm = MappoConfig.get_from_yaml()
    cfg = ExperimentConfig.get_from_yaml()
    if defaults:
        return task, algorithm, cfg
    task = ClippedTask(
        name=task.name, config={**task.config, "local_reward": SETTINGS["local_reward"]}
    )
    fields = {f: getattr(algorithm, f) for f in algorithm.__dataclass_fields__}
    algorithm = (NormalizedMappoConfig if SETTINGS["normalize_advantage"] else MappoConfig)(
        **{**fields, "use_tanh_normal": SETTINGS["use_tanh_normal"]}
    )
    cfg.on_policy_n_minibatch_iters = SETTINGS["on_policy_n_minibatch_iters"]
    cfg.lr = SETTINGS["lr"]
    return task, algorithm, cfg


def shrink_output_layer(experiment: Experiment, scale: float) -> None:
    """Scale the policy's last linear layer by ``scale`` (its bias to 0): mean action ≈ 0."""
    last = [m for m in experiment.policy.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.mul_(scale)
        last.bias.zero_()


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
    torch.set_num_threads(TORCH_THREADS)
    defaults = "--benchmarl-defaults" in argv
    task_name, cond, seed, steps, episodes, out = [a for a in argv if a != "--benchmarl-defaults"]
    seed, steps, episodes, out = int(seed), int(steps), int(episodes), Path(out)
    task, algorithm, cfg = configure(task_name, cond, defaults)
    env = FormationTask[task_name.upper()].get_task(config={**task.config, "local_reward": 0.0})
    env = env.get_env_fun(1, True, 0, "cpu")()  # evaluation: the honest cost, team reward
    n_agents = env.n_agents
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
        algorithm_config=algorithm,
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=seed,
        config=cfg,
    )
    if not defaults:
        shrink_output_layer(experiment, SETTINGS["last_layer_scale"])
    experiment.run()
    policy = TorchPolicy(experiment.policy)
    traces = rollout(env, policy, range(EVAL_SEED, EVAL_SEED + episodes))
    metrics = [episode_metrics(t) for t in traces]
    result = {
        "task": task_name,
        "conditions": cond,
        "seed": seed,
        "agent_steps": experiment.total_frames * n_agents,
        "settings": "benchmarl-defaults" if defaults else SETTINGS,
        "episodes": [
            {"cost": m.cost, "terminated": bool(m.terminated), "success": bool(m.success)}
            for m in metrics
        ],
    }
    (out / "result.json").write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""formation_envs.benchmarl: the five tasks as BenchMARL tasks, trained for one tiny iteration
(±1 actions, an ``n_agents`` formation, evaluation videos), and found by BenchMARL's Hydra
command line.

Skipped without BenchMARL (its extra pins ``torchrl<0.12``, so it is not in the test extra).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("benchmarl")

from benchmarl.algorithms import MappoConfig  # noqa: E402
from benchmarl.experiment import Experiment, ExperimentConfig  # noqa: E402
from benchmarl.models.mlp import MlpConfig  # noqa: E402

from formation_envs import TASKS  # noqa: E402
from formation_envs.benchmarl import FormationTask, task_yaml  # noqa: E402
from formation_envs.torchrl import TorchRLFormationEnv  # noqa: E402


def test_every_task_is_a_benchmarl_task():
    assert [t.name.lower() for t in FormationTask] == list(TASKS)


@pytest.mark.parametrize("task", list(FormationTask), ids=lambda t: t.name.lower())
def test_task_specs(task):
    t = task.get_task(config={"max_steps": 7})
    env = t.get_env_fun(num_envs=3, continuous_actions=True, seed=0, device="cpu")()
    n, d = env.n_agents, env.config.dim
    assert t.max_steps(env) == 7
    assert t.group_map(env) == {"agents": [f"agent_{i}" for i in range(n)]}
    assert t.observation_spec(env)["agents", "observation"].shape == (n, env.layout.size)
    assert t.action_spec(env)["agents", "action"].shape == (n, d)
    assert t.state_spec(env)["state"].shape == (2 * n * d,)
    assert t.info_spec(env) is None
    with pytest.raises(ValueError, match="continuous force actions only"):
        t.get_env_fun(num_envs=3, continuous_actions=False, seed=0, device="cpu")


def test_saturated_task_exposes_actuator_infos():
    t = FormationTask.DISTANCE.get_task(config={"conditions": "saturated"})
    env = t.get_env_fun(num_envs=2, continuous_actions=True, seed=0, device="cpu")()
    info = t.info_spec(env)
    assert set(info["agents", "info"].keys()) == {"applied_force", "saturated"}


def _tiny_config(tmp_path) -> ExperimentConfig:
    cfg = ExperimentConfig.get_from_yaml()
    cfg.max_n_iters = 1
    cfg.max_n_frames = None
    cfg.on_policy_collected_frames_per_batch = 40
    cfg.on_policy_n_envs_per_worker = 4  # one batched env of 4 copies
    cfg.on_policy_n_minibatch_iters = 1
    cfg.on_policy_minibatch_size = 20
    cfg.evaluation = False
    cfg.loggers = []
    cfg.create_json = False
    cfg.checkpoint_interval = 0
    cfg.checkpoint_at_end = False
    cfg.save_folder = str(tmp_path)
    return cfg


def _experiment(task, cfg) -> Experiment:
    return Experiment(
        task=task,
        algorithm_config=MappoConfig.get_from_yaml(),
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=0,
        config=cfg,
    )


def test_mappo_trains_one_iteration(tmp_path):
    experiment = _experiment(
        FormationTask.DISTANCE.get_task(config={"max_steps": 10}), _tiny_config(tmp_path)
    )
    before = [p.detach().clone() for p in experiment.policy.parameters()]
    experiment.run()
    assert experiment.total_frames == 40
    after = list(experiment.policy.parameters())
    assert any(not (a == b).all() for a, b in zip(after, before, strict=True))


def test_mappo_with_unit_actions_n_agents_and_evaluation_videos(tmp_path, monkeypatch):
    """``normalize_actions=True`` (the shipped yaml's choice) and a 5-agent formation train one
    iteration; the evaluation renders copy 0 at every step (BenchMARL's video frames)."""
    pytest.importorskip("matplotlib")
    frames = []
    render = TorchRLFormationEnv.render

    def recorded(self, **kwargs):
        frames.append(render(self, **kwargs))
        return frames[-1]

    monkeypatch.setattr(TorchRLFormationEnv, "render", recorded)
    cfg = _tiny_config(tmp_path)
    cfg.evaluation, cfg.render = True, True
    cfg.create_json = True  # BenchMARL evaluates only when something records the result
    cfg.evaluation_interval, cfg.evaluation_episodes = 40, 2
    task = FormationTask.BEARING.get_task(
        config={"max_steps": 10, "normalize_actions": True, "n_agents": 5}
    )
    experiment = _experiment(task, cfg)
    spec = experiment.env_func().full_action_spec["agents", "action"]
    assert spec.shape[-2:] == (5, 2) and (spec.space.high == 1).all()
    experiment.run()
    assert experiment.total_frames == 40
    assert len(frames) >= 9 and frames[0].ndim == 3 and frames[0].shape[2] == 3


def test_shipped_yaml_is_the_tasks_config():
    for task in FormationTask:
        assert task_yaml(task.name.lower()).is_file()
        config = task.get_from_yaml().config
        assert config["normalize_actions"] is True and config["n_agents"] is None
        env = task.get_from_yaml().get_env_fun(2, True, 0, "cpu")()
        assert env.config.normalize_actions and env.task == task.name.lower()


def test_hydra_finds_the_task_config():
    """BenchMARL's Hydra app composes ``task=formation_envs/<task>`` (the plugin's search path)
    and resolves it to the task (the plugin's registry entry), overrides included."""
    import benchmarl
    from benchmarl.hydra_config import load_task_config_from_hydra
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    conf = str(Path(benchmarl.__file__).parent / "conf")
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=conf, version_base=None):
        cfg = compose(
            "config",
            overrides=["algorithm=mappo", "task=formation_envs/angle", "task.n_agents=6"],
        )
    task = load_task_config_from_hydra(cfg.task, "formation_envs/angle")
    assert task.name == "ANGLE" and task.config["n_agents"] == 6


@pytest.mark.slow  # a subprocess that imports torch and BenchMARL and trains one iteration
def test_benchmarl_command_line_runs_a_formation_task(tmp_path):
    overrides = [
        "algorithm=mappo",
        "task=formation_envs/distance",
        "task.max_steps=10",
        "experiment.max_n_iters=1",
        "experiment.max_n_frames=null",
        "experiment.on_policy_collected_frames_per_batch=40",
        "experiment.on_policy_n_envs_per_worker=4",
        "experiment.on_policy_n_minibatch_iters=1",
        "experiment.on_policy_minibatch_size=20",
        "experiment.evaluation=false",
        "experiment.loggers=[]",
        "experiment.create_json=false",
        "experiment.checkpoint_at_end=false",
        f"experiment.save_folder={tmp_path}",
        f"hydra.run.dir={tmp_path / 'hydra'}",
    ]
    out = subprocess.run(
        [sys.executable, "-m", "benchmarl.run", *overrides],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "Task: formation_envs/distance" in out.stdout

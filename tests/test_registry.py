"""Registry completeness (as in VMAS): every task module in the package folder is registered,
every task has a PettingZoo module and a gymnasium id, and the three tables agree."""

from __future__ import annotations

import importlib
import inspect
import pathlib

import gymnasium

import formation_envs
from formation_envs.env import FormationParallelEnv

PACKAGE_DIR = pathlib.Path(formation_envs.__file__).parent


def versioned_modules() -> set[str]:
    return {f"formation_envs.{p.stem}" for p in PACKAGE_DIR.glob("*_v[0-9]*.py")}


def test_every_versioned_module_is_a_registered_task():
    found = versioned_modules()
    assert found, f"no *_v0.py modules under {PACKAGE_DIR}"
    registered = set(formation_envs.TASK_MODULES.values())
    assert found == registered, (
        f"unregistered modules: {sorted(found - registered)}; "
        f"registered but missing: {sorted(registered - found)}"
    )


def test_every_task_has_a_module_and_a_gym_id():
    tasks = set(formation_envs.TASKS)
    assert set(formation_envs.TASK_MODULES) == tasks
    gym_tasks = list(formation_envs.GYM_IDS.values())
    assert sorted(gym_tasks) == sorted(tasks), "each task needs exactly one gymnasium id"


def test_gym_ids_are_registered_on_import(gym_id):
    assert gym_id in gymnasium.registry
    spec = gymnasium.spec(gym_id)
    assert spec.kwargs["task"] == formation_envs.GYM_IDS[gym_id]
    assert gym_id.startswith("formation_envs/") and gym_id.endswith("-v0")


def test_gym_make_builds_that_task(gym_id):
    env = gymnasium.make(gym_id)
    task = formation_envs.GYM_IDS[gym_id]
    assert env.unwrapped.config.task.name == task
    paper = formation_envs.TASKS[task].presets[formation_envs.TASKS[task].default_preset]
    assert env.unwrapped.config.formation is paper.formation


def test_task_module_follows_pettingzoo_convention(task_name, task_module):
    for name in ("env", "parallel_env", "raw_env"):
        fn = getattr(task_module, name)
        assert callable(fn)
        assert fn.__doc__ and "Description" in fn.__doc__, f"{name} needs the task's doc page"
    par = task_module.parallel_env()
    assert isinstance(par, FormationParallelEnv)
    assert par.unwrapped.config.task.name == task_name
    assert par.metadata["name"] == f"{task_name}_v0"
    aec = task_module.env()
    assert aec.unwrapped.config.task.name == task_name
    doc = inspect.getdoc(task_module) or ""
    for section in ("Description", "Version History"):
        assert section in doc, f"{task_module.__name__} docstring lacks {section}"


def test_exports():
    for name in ("Formation", "Displacement", "Distance", "Bearing", "Angle", "RigidityReport"):
        assert name in formation_envs.__all__ and hasattr(formation_envs, name)


def test_the_five_paper_tasks_exist():
    five = {"displacement", "distance", "bearing", "angle", "heterogeneous"}
    assert five <= set(formation_envs.TASKS)
    for task in five:
        assert "paper" in formation_envs.TASKS[task].presets
    presets = formation_envs.TASKS["displacement"].presets
    assert len(presets["paper"].formation.constraints) == 4  # cyclic ring
    assert len(presets["paper_line"].formation.constraints) == 3  # acyclic line


def test_module_importable_by_name(task_name):
    mod = importlib.import_module(formation_envs.TASK_MODULES[task_name])
    assert getattr(formation_envs, f"{task_name}_v0") is mod
    assert mod.__name__ == f"formation_envs.{task_name}_v0"


def test_gym_make_time_limit_is_the_envs_own_horizon():
    """``gym.make(id)`` truncates at the default horizon; ``gym.make(id, max_steps=N)`` (or a
    ``dt`` that changes the horizon) at N, with gymnasium's ``TimeLimit`` there, and no
    warning: the entry point sets the limit (the registered spec has none)."""
    import warnings

    import numpy as np

    from formation_envs.config import make_config

    for env_id, task in formation_envs.GYM_IDS.items():
        assert gymnasium.spec(env_id).max_episode_steps is None, env_id
        made = gymnasium.make(env_id)
        assert made.spec.max_episode_steps == make_config(task).max_steps, env_id
    for kwargs, steps in (({}, 400), ({"max_steps": 450}, 450), ({"max_cycles": 30}, 30)):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            env = gymnasium.make("formation_envs/Distance-v0", **kwargs)
        assert env.spec.max_episode_steps == steps
        env.reset(seed=0)
        zero = np.zeros(env.action_space.shape, np.float32)
        flags = [env.step(zero)[3] for _ in range(steps)]
        assert flags[-1] and not any(flags[:-1]), kwargs
    assert gymnasium.make("formation_envs/Distance-v0", dt=0.01).spec.max_episode_steps == 2000
    # gymnasium's own max_episode_steps= still adds its outer limit
    short = gymnasium.make("formation_envs/Distance-v0", max_episode_steps=3)
    short.reset(seed=0)
    zero = np.zeros(short.action_space.shape, np.float32)
    assert [short.step(zero)[3] for _ in range(3)] == [False, False, True]


def test_gym_make_refuses_frameskip_as_python_does():
    import pytest

    with pytest.raises(TypeError, match="unexpected keyword argument 'frameskip'.*dt"):
        gymnasium.make("formation_envs/Distance-v0", frameskip=2)


def test_module_prefixed_id_registers_in_a_fresh_process():
    """``"formation_envs:formation_envs/Distance-v0"`` works where nothing imported the package
    (a "spawn" worker)."""
    import os
    import subprocess
    import sys

    code = (
        "import gymnasium as gym; "
        "env = gym.make('formation_envs:formation_envs/Distance-v0'); "
        "env.reset(seed=0); print(env.spec.id)"
    )
    root = PACKAGE_DIR.parent
    out = subprocess.run(
        [sys.executable, "-c", code],
        check=True,
        capture_output=True,
        text=True,
        cwd=str(root),
        env={**os.environ, "PYTHONPATH": str(root)},
    )
    assert out.stdout.strip() == "formation_envs/Distance-v0"


def test_normalized_actions_pass_every_checker_on_every_form(task_name, task_module):
    """``normalize_actions=True``: PettingZoo's API and seed tests, gymnasium's and SB3's
    ``check_env``, the SB3 VecEnv, and the vector copies against single envs
    (:func:`formation_envs.testing.check_formation_env`), with ``[-1, 1]`` spaces everywhere."""
    import gymnasium as gym
    import numpy as np

    from formation_envs.sb3 import SharedPolicyVecEnv
    from formation_envs.testing import check_formation_env
    from formation_envs.vector import FormationVectorEnv

    kwargs = {"normalize_actions": True, "max_steps": 6}
    check_formation_env(lambda: task_module.parallel_env(**kwargs), steps=8, physics=False)
    env_id = next(i for i, t in formation_envs.GYM_IDS.items() if t == task_name)
    spaces = [
        task_module.parallel_env(**kwargs).action_space("agent_0"),
        gym.make(env_id, **kwargs).action_space,
        FormationVectorEnv(task_name, 2, **kwargs).single_action_space,
        SharedPolicyVecEnv(task_name, 2, **kwargs).action_space,
    ]
    for space in spaces:
        assert np.all(space.low == -1.0) and np.all(space.high == 1.0), space

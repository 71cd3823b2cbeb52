"""BenchMARL tasks for the five formation tasks, backed by :class:`TorchRLFormationEnv`.

``FormationTask.DISTANCE.get_task(config={...})`` is a BenchMARL ``TaskClass``; ``config``
holds the task's keyword arguments (as for ``<task>_v0.parallel_env``: ``preset``,
``n_agents``, ``max_steps``, ``conditions``, ``normalize_actions`` …), ``{}`` for the
defaults. ``FormationTask.DISTANCE.get_from_yaml()`` reads the shipped
``formation_envs/conf/task/formation_envs/distance.yaml`` (±1 actions), the config BenchMARL's
command line uses: ``python -m benchmarl.run algorithm=mappo task=formation_envs/distance``
(found through the Hydra plugin ``hydra_plugins/formation_envs_benchmarl``).
BenchMARL's vectorised collection asks :meth:`FormationTaskClass.get_env_fun` for
``num_envs`` copies, which become the ``num_envs`` of one batched
:class:`~formation_envs.torchrl.TorchRLFormationEnv`; its evaluation videos are copy 0's
``render(mode="rgb_array")`` frames (with matplotlib installed, the ``render`` extra).

Needs the optional extra: ``pip install 'formation-envs[benchmarl]'`` (BenchMARL 1.5 pins
``torchrl<0.12``; :class:`TorchRLFormationEnv` works with torchrl ≥ 0.11.1).
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from pathlib import Path
from typing import Any

try:
    from benchmarl.environments.common import Task, TaskClass
except ImportError as err:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        "formation_envs.benchmarl needs BenchMARL: pip install 'formation-envs[benchmarl]'"
    ) from err
from torchrl.data import Composite
from torchrl.envs import EnvBase

from formation_envs.torchrl import GROUP, TorchRLFormationEnv


class FormationTaskClass(TaskClass):
    """One formation task for BenchMARL: continuous forces, one group ``"agents"``.

    The policy sees ``("agents", "observation")``; centralised critics (MAPPO, MASAC …) also
    get the global ``"state"``. Per-agent actuator infos (``force_limit`` set) are BenchMARL
    infos; the ``"mask"`` of a failure condition is not passed on (BenchMARL has no agent mask).
    """

    def get_env_fun(
        self, num_envs: int, continuous_actions: bool, seed: int | None, device: Any
    ) -> Callable[[], EnvBase]:
        if not continuous_actions:
            raise ValueError(
                "formation tasks have continuous force actions only; "
                "use prefer_continuous_actions=True and a continuous-action algorithm"
            )
        task, config = self.name.lower(), dict(self.config)
        return lambda: TorchRLFormationEnv(task, num_envs, device=device, seed=seed, **config)

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def has_render(self, env: EnvBase) -> bool:
        return importlib.util.find_spec("matplotlib") is not None

    def max_steps(self, env: EnvBase) -> int:
        return env.config.max_steps

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return env.group_map

    def observation_spec(self, env: EnvBase) -> Composite:
        group = env.full_observation_spec_unbatched[GROUP]
        return Composite({GROUP: Composite(observation=group["observation"], shape=group.shape)})

    def info_spec(self, env: EnvBase) -> Composite | None:
        group = env.full_observation_spec_unbatched[GROUP]
        if "info" not in group.keys():
            return None
        return Composite({GROUP: Composite(info=group["info"], shape=group.shape)})

    def state_spec(self, env: EnvBase) -> Composite | None:
        return Composite(state=env.full_observation_spec_unbatched["state"])

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec_unbatched

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        return None

    @staticmethod
    def env_name() -> str:
        return "formation_envs"


class FormationTask(Task):
    """The five formation tasks as a BenchMARL task enum."""

    DISPLACEMENT = None
    DISTANCE = None
    BEARING = None
    ANGLE = None
    HETEROGENEOUS = None

    @staticmethod
    def associated_class():
        return FormationTaskClass

    def get_from_yaml(self, path: str | None = None) -> TaskClass:
        """The task with the keyword arguments of the yaml file ``path`` (default: the shipped
        ``conf/task/formation_envs/<task>.yaml``, which BenchMARL's command line reads too)."""
        from omegaconf import OmegaConf  # a BenchMARL dependency (Hydra's configs)

        config = OmegaConf.load(task_yaml(self.name.lower()) if path is None else path)
        return self.get_task(config=OmegaConf.to_container(config))


#: The folder of the shipped task configs (Hydra's ``task`` group ``formation_envs/<task>``).
CONFIG_DIR = Path(__file__).resolve().parent / "conf" / "task" / FormationTaskClass.env_name()


def task_yaml(task: str) -> Path:
    """The shipped BenchMARL config of ``task``."""
    return CONFIG_DIR / f"{task}.yaml"


def register_tasks() -> None:
    """Add ``formation_envs/<task>`` to BenchMARL's ``task_config_registry``, which its Hydra
    command line (``benchmarl.run``) looks tasks up in."""
    from benchmarl.environments import task_config_registry

    env_name = FormationTaskClass.env_name()
    for task in FormationTask:
        task_config_registry.setdefault(f"{env_name}/{task.name.lower()}", task)

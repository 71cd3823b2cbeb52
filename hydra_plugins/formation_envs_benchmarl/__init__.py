"""Hydra plugin: BenchMARL's command line finds the formation tasks.

``python -m benchmarl.run algorithm=mappo task=formation_envs/distance`` needs two things that
BenchMARL keeps for its own environments: the task's yaml on Hydra's search path (this
plugin appends ``pkg://formation_envs.conf``, which holds ``task/formation_envs/<task>.yaml``)
and the task in ``benchmarl.environments.task_config_registry`` (added here when BenchMARL is
already imported, as it is by ``benchmarl.run``, so other Hydra apps never import torch).
"""

from __future__ import annotations

import sys

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin


class FormationEnvsSearchPath(SearchPathPlugin):
    """Appends the formation tasks' BenchMARL configs to Hydra's search path."""

    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        search_path.append(provider="formation_envs", path="pkg://formation_envs.conf")


if "benchmarl.environments" in sys.modules:
    from formation_envs.benchmarl import register_tasks

    register_tasks()

"""formation_envs: multi-agent formation control environments in port-Hamiltonian form.

Task modules (PettingZoo): ``displacement_v0``, ``distance_v0``, ``bearing_v0``, ``angle_v0``,
``heterogeneous_v0``. Importing the package registers the centralised gymnasium views
``formation_envs/<Task>-v0``.

Example (the paper's distance example under its passivity controller)::

    >>> from formation_envs import distance_v0
    >>> from baselines import PassivityController
    >>> env = distance_v0.parallel_env(preset="paper", max_steps=200)
    >>> controller = PassivityController(env)
    >>> observations, infos = env.reset(seed=0)
    >>> while env.agents:
    ...     observations, rewards, terms, truncs, infos = env.step(controller(observations))
    >>> bool(infos["agent_0"]["formation_error"] < 1e-2)
    True
"""

from formation_envs.constraints import Angle, Bearing, Displacement, Distance, SignedArea
from formation_envs.errors import ConfigError, FormationError, UnknownNameError
from formation_envs.formation import Formation, RigidityReport
from formation_envs.observation import ObservationLayout
from formation_envs.registration import GYM_IDS, register_all
from formation_envs.tasks import TASKS

register_all()

#: The PettingZoo task modules, by task name.
TASK_MODULES: dict[str, str] = {name: f"formation_envs.{name}_v0" for name in TASKS}

__all__ = [
    "GYM_IDS",
    "TASKS",
    "TASK_MODULES",
    "Angle",
    "ConfigError",
    "FormationError",
    "UnknownNameError",
    "Bearing",
    "Displacement",
    "Distance",
    "Formation",
    "ObservationLayout",
    "RigidityReport",
    "SignedArea",
]
__version__ = "0.1.0"

"""formation_envs: multi-agent formation control environments in port-Hamiltonian form."""

from formation_envs.constraints import Angle, Bearing, Displacement, Distance
from formation_envs.formation import Formation, RigidityReport

__all__ = ["Angle", "Bearing", "Displacement", "Distance", "Formation", "RigidityReport"]
__version__ = "0.1.0"

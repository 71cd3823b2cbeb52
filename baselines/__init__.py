"""Reference policies: the paper's passivity-based formation controllers (SPEC §3)."""

from baselines.passivity import Gains, PassivityController, formation_force, velocity_force

__all__ = ["Gains", "PassivityController", "formation_force", "velocity_force"]

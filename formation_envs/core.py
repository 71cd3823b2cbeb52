"""Batch-first simulator: B formations of N agents stepped together, no per-agent loops.

The world owns the physics and the formation quantities; environments own the API. Arrays are
``(B, N, d)``; the single environments use B = 1.
"""

from __future__ import annotations

import numpy as np

from formation_envs.dynamics import tracking_energy, zoh_step
from formation_envs.formation import Formation
from formation_envs.observation import ObservationBuilder

Array = np.ndarray


class FormationSim:
    """State (q, q̇) of B copies of one formation, with exact ZOH steps.

    Args:
        formation: the constraint set (shared by all copies).
        masses, friction: plant parameters m_i, D^r_i, each ``(B, N)``.
        target_velocity: v*, ``(B, d)``.
        dt: control period in seconds.
    """

    def __init__(
        self,
        formation: Formation,
        masses: Array,
        friction: Array,
        target_velocity: Array,
        dt: float,
    ) -> None:
        self.formation = formation
        self.masses = np.asarray(masses, dtype=float)
        self.friction = np.asarray(friction, dtype=float)
        self.target_velocity = np.asarray(target_velocity, dtype=float)
        self.dt = float(dt)
        self.obs_builder = ObservationBuilder(formation)
        bsz, n, d = self.masses.shape[0], formation.n_agents, formation.dim
        self.q = np.zeros((bsz, n, d))
        self.qdot = np.zeros((bsz, n, d))
        pairs = formation.sensing_pairs
        self._pairs = (pairs[:, 0], pairs[:, 1])
        self._all_pairs = np.triu_indices(n, 1) if n <= 256 else None

    @property
    def num_envs(self) -> int:
        return self.q.shape[0]

    def set_state(self, q: Array, qdot: Array, index: Array | slice = slice(None)) -> None:
        self.q[index] = q
        self.qdot[index] = qdot

    def step(self, force: Array) -> None:
        """Hold ``force`` (B, N, d) for one control period."""
        self.q, self.qdot = zoh_step(self.q, self.qdot, force, self.masses, self.friction, self.dt)

    # -------------------------------------------------------------- measured quantities
    def hamiltonian(self) -> Array:
        """H^cl = Σ_i |p_i − m_i v*|²/(2 m_i) + formation energy (SPEC §3), ``(B,)``."""
        return tracking_energy(self.qdot, self.masses, self.target_velocity) + self.formation.energy(
            self.q
        )

    def formation_error(self) -> Array:
        """max |e| over all constraints, ``(B,)``."""
        return self.formation.max_error(self.q)

    def velocity_error(self) -> Array:
        """max_i |q̇_i − v*|, ``(B,)``."""
        xi = self.qdot - self.target_velocity[:, None, :]
        return np.sqrt(np.max(np.einsum("bni,bni->bn", xi, xi), axis=1))

    def _min_over(self, pairs: tuple[Array, Array]) -> Array:
        i, j = pairs
        diff = self.q[:, j] - self.q[:, i]
        return np.sqrt(np.min(np.einsum("bpi,bpi->bp", diff, diff), axis=1))

    def min_distance(self) -> Array:
        """Smallest distance between any two agents, ``(B,)`` (constraint pairs when N > 256)."""
        return self._min_over(self._all_pairs if self._all_pairs is not None else self._pairs)

    def min_constraint_distance(self) -> Array:
        """Smallest distance between two agents sharing a constraint, ``(B,)``: where bearings
        and angles become undefined (the termination test)."""
        return self._min_over(self._pairs)

    def is_finite(self) -> Array:
        return np.all(np.isfinite(self.q), axis=(1, 2)) & np.all(np.isfinite(self.qdot), axis=(1, 2))

    def observations(self) -> Array:
        """Local observations of every agent, ``(B, N, obs_size)``."""
        return self.obs_builder.build(self.q, self.qdot, self.target_velocity)

    def global_state(self) -> Array:
        """[q − centroid, q̇ − v*] flattened per copy, ``(B, 2·N·d)``."""
        centred = self.q - self.q.mean(axis=1, keepdims=True)
        xi = self.qdot - self.target_velocity[:, None, :]
        return np.concatenate([centred.reshape(self.num_envs, -1), xi.reshape(self.num_envs, -1)], 1)

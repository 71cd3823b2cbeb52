"""Per-agent rewards: each agent's own share of the per-step cost (docs/theory.md §10).

The env's reward is the team's, r_k = −dt · c_k (plus the termination charge), with
c_k = H^cl + w_u Σ_i |ũ_i|². It splits into agents' own terms,

    c_{k,i} = m_i |ξ_i|²/2 + Σ_{j ∋ i} w_j |e_j|² / |members_j| + w_u |ũ_i|²,

each constraint's energy shared equally by its members, so Σ_i c_{k,i} = c_k on the nominal
plant. With the *local weight* β ∈ [0, 1], agent i is rewarded

    r_{k,i} = r_k + β · (−dt · c_k) · (N · c_{k,i} / Σ_l c_{k,l} − 1),

so the agents' rewards always average to the team reward r_k (the termination charge stays the
team's) and β = 0 is the team reward itself. The split is proportional to the terms c_{k,i}, so
it also holds under the conditions whose H^cl leaves failed agents out.
"""

from __future__ import annotations

import numpy as np

from formation_envs.config import EnvConfig
from formation_envs.engine import Engine, StepResult, step_rewards
from formation_envs.errors import ConfigError
from formation_envs.formation import Formation
from formation_envs.perturbations import constraint_energy_weights, membership

Array = np.ndarray


def check_local_weight(beta: object) -> float:
    """β as a float in [0, 1]; ``ConfigError`` (a ``ValueError``) naming it otherwise."""
    if (
        isinstance(beta, bool)
        or not isinstance(beta, int | float | np.floating | np.integer)
        or not 0.0 <= float(beta) <= 1.0
    ):
        raise ConfigError(f"local_reward must be a number in [0, 1] (the weight β), got {beta!r}")
    return float(beta)


class CostShares:
    """The agents' own terms c_{k,i} of one formation (module docstring)."""

    def __init__(self, formation: Formation, effort_weight: float) -> None:
        member = membership(formation)  # (C, N) bool
        self.formation = formation
        self.effort_weight = float(effort_weight)
        self.energy_weights = constraint_energy_weights(formation)  # w_j, (C,)
        self.share = member / member.sum(axis=1, keepdims=True)  # 1/|members_j|, (C, N)

    def terms(
        self,
        q: Array,
        qdot: Array,
        masses: Array,
        v_star: Array,
        force: Array,
        errors: Array | None = None,
    ) -> Array:
        """c_{k,i}, (B, N), of positions ``q`` and velocities ``qdot`` (B, N, d), masses (B, N),
        v* (B, d) and the applied force ũ (B, N, d); ``errors``: |e| per constraint of ``q``
        (B, C) when already known (``FormationSim.constraint_errors``)."""
        xi = qdot - v_star[:, None, :]
        return (
            0.5 * masses * np.einsum("bni,bni->bn", xi, xi)
            + self.energy_shares(q, errors)
            + self.effort_weight * np.einsum("bni,bni->bn", force, force)
        )

    def energy_shares(self, q: Array, errors: Array | None = None) -> Array:
        """Σ_{j ∋ i} w_j |e_j|² / |members_j|, (B, N) (``errors`` as in :meth:`terms`)."""
        if errors is None:
            errors = self.formation.constraint_errors(q)
        return (self.energy_weights * np.square(errors)) @ self.share


def agent_rewards(team: Array, step_reward: Array, terms: Array, beta: float) -> Array:
    """r_{k,i} (B, N) from the team rewards r_k (B,), their per-step parts −dt · c_k (B,) and
    the terms c_{k,i} (B, N), with weight β (module docstring). A copy whose terms do not sum
    to a finite positive number (a frozen, broken copy) keeps the team reward for every agent."""
    n = terms.shape[1]
    total = terms.sum(axis=1)
    ok = np.isfinite(total) & (total > 0) & np.isfinite(step_reward)
    frac = terms / np.where(ok, total, 1.0)[:, None]
    spread = np.where(ok[:, None], n * frac - 1.0, 0.0)  # averages to 0 over the agents
    return team[:, None] + beta * np.where(ok, step_reward, 0.0)[:, None] * spread


class LocalRewards:
    """Each agent's reward r_{k,i} (B, N) of an :class:`~formation_envs.engine.Engine`'s step
    with local weight β (module docstring); β = 0 repeats the team reward."""

    def __init__(self, config: EnvConfig, beta: float) -> None:
        self.config = config
        self.beta = check_local_weight(beta)
        self.shares = CostShares(config.formation, config.effort_weight) if self.beta else None

    def __call__(self, engine: Engine, res: StepResult) -> Array:
        """r_{k,i} of the step ``res`` (an ``Engine.step`` result), from the state before any
        reset of the finished copies."""
        n = self.config.n_agents
        if self.shares is None:
            return np.repeat(res.rewards[:, None], n, axis=1)
        sim = engine.sim
        with np.errstate(invalid="ignore", over="ignore"):  # a frozen, broken copy: team reward
            step_reward = step_rewards(self.config, res.costs)
            terms = self.shares.terms(
                sim.q, sim.qdot, sim.masses, sim.target_velocity, engine.applied_force,
                sim.constraint_errors(),
            )  # fmt: skip
            return agent_rewards(res.rewards, step_reward, terms, self.beta)

"""The PettingZoo Parallel environment shared by all five tasks.

The class docstring of each task module (``formation_envs.distance_v0`` …) is that task's page;
this module documents what they have in common.
"""

from __future__ import annotations

import textwrap
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec, parallel_to_aec_wrapper

from formation_envs.conditions import BENCHMARK_CONDITIONS, conditions_doc
from formation_envs.config import EnvConfig, make_config
from formation_envs.engine import (
    _REAL_KINDS,
    RESET_OPTIONS,
    Engine,
    SingleEngineView,
    as_action_array,
    check_reset_options,
    render_fps,
)
from formation_envs.errors import ActionError, ConfigError, ResetNeededError
from formation_envs.observation import ObservationLayout
from formation_envs.render import RenderMixin
from formation_envs.seeding import check_seed

Array = np.ndarray

COMMON_DOC = """
    **Agents.** ``agent_0 … agent_{N−1}``: point masses in R^d in port-Hamiltonian form
    (docs/theory.md §1): q̇_i = p_i/m_i, ṗ_i = −D^r_i q̇_i + u_i. The force u_i is held over
    each control period ``dt`` and the plant is integrated exactly (zero-order hold).

    **Action space.** ``Box(−max_force, max_force, (d,), float32)`` per agent: the force u_i in
    newtons (signed). ``normalize_actions=True`` makes it ``Box(−1, 1, (d,))``, the force being u_i
    = a_i · max_force (for RLlib's action normalisation, TorchRL's TanhNormal, SAC …). A NaN, inf,
    wrongly shaped or out-of-bounds action, or one that is not real numbers (complex, strings,
    ``None``), raises ``formation_envs.errors.ActionError`` (a ``ValueError``) naming the agent;
    nothing is clipped or converted silently (ints and bools are numbers). ``step()`` before
    ``reset()`` raises ``ResetNeededError``. Actions named for an agent that has left (a removed
    failed agent) are ignored, as in MPE2. The default ``max_force`` = 10 N fits the tasks' force
    scale: it covers the paper controller's forces from every paper preset (at most 6 N per
    component), the 99th percentile of its forces from random starts on every task (≤ 5 N; ≤ 15 N
    with a sensing delay) and is 5 × the "hard" actuator limit (2 N); only the rare near-collision
    starts of the bearing and angle laws ask for more, and ``PassivityController(env,
    saturate=True)`` clips those to the space. Uniformly random actions then cost, over 50 steps of
    the distance task from random starts, a median return of about −1e3 (−1e7 at the former 100 N;
    −18 for zero force).

    **Observation space.** ``Box(−inf, inf, (layout.size,), float32)``, local to the agent:
    its velocity error ξ_i = q̇_i − v* and one slot per constraint it belongs to (relative
    positions/velocities of the other members, target, error), padded to the largest degree with
    a mask; with ``neighbours=k``, k more slots [mask, r, w] for the k nearest agents within
    ``sensing_radius`` (1 m by default), nearest first, constrained or not (exact and undelayed;
    what ``PassivityController(env, barrier=True)`` senses, docs/theory.md §11).
    Named slices: ``env.unwrapped.layout`` (:class:`~formation_envs.observation.
    ObservationLayout`). ``state()`` is the global state [q − centroid, q̇ − v*].
    Ground truth (not what agents observe): ``env.unwrapped.positions`` and
    ``env.unwrapped.velocities``, ``(N, d)`` arrays.

    **Rewards.** Shared by all agents: r_k = −dt · c_k, c_k = H^cl + effort_weight · Σ_i |ũ_i|²
    (ũ: the applied force), with the closed-loop Hamiltonian
    H^cl = Σ_i |p_i − m_i v*|²/(2m_i) + formation energy (docs/theory.md §3), after the step.
    The episode cost is −Σ r. A terminated episode (collision, non-finite state) is charged the
    rest of its horizon in its last reward: r_τ = −dt · (c_τ + (T − τ) · M_τ), with
    M_τ = max(H^cl(s_0), c_1, …, c_τ) its worst per-step cost and T = ``max_steps``. So no
    policy gains by ending early: the charge is at least the cost of any continuation whose
    per-step costs stay at or below M_τ (the argument: docs/theory.md §9). Episodes that run to
    the horizon are unaffected. ``reward="log"`` trains on the bounded
    r_k = −dt · log(1 + min(c_k, C)/s) instead, ending once c_k > C and charging
    dt · (T − τ) · log(1 + C/s) (docs/theory.md §12); evaluations measure the honest cost.

    **Starting state.** ``preset="paper"``: the paper's example exactly (docs/theory.md §4).
    ``preset=None`` (default): a random placement of the target shape (a motion the constraints
    are invariant to) plus Gaussian offsets of ``start_noise`` × mean constraint length per
    agent, zero velocity, drawn from the env's RNG seeded by ``reset(seed=)``.
    ``initial_positions`` fixes the start.

    **Episode end.** Agents are points: they may pass through each other. Terminated when two
    agents that share a constraint come closer than ``collision_radius`` (0.05 m by default;
    their bearing or angle becomes undefined), or with ``collisions="any"`` any two agents,
    or the state stops being finite (the last
    finite observation is returned). Truncated after ``max_steps`` steps. After the end
    ``env.agents`` is empty; ``step({})`` then returns empty dicts (as PettingZoo's own envs, which
    SuperSuit's ``black_death_v3`` relies on), any other action raises until ``reset()``.

    **Info.** ``infos[agent]``: ``hamiltonian`` (H^cl), ``formation_error`` (max |e| over all
    constraints), ``velocity_error`` (max_i |q̇_i − v*|), ``min_distance`` (any two agents),
    ``min_constraint_distance`` (agents sharing a constraint; both +inf when no such pair is
    left after a failure), ``control_effort`` (Σ_i |u_i|² of the step), ``closest_i`` and
    ``closest_j`` (the indices i < j of the closest two agents, as numbers; −1 when fewer than
    two are left).

    **Arguments.** ``preset``, ``formation`` (a custom :class:`~formation_envs.Formation` of the
    task's constraint types; it must be infinitesimally rigid unless ``allow_flexible=True``),
    ``n_agents`` N ≥ 3 and ``dim`` (2 or 3; angles: 2) for the task's rigid N-agent lattice
    formation instead of the paper's (:func:`formation_envs.shapes.lattice_formation`),
    ``initial_positions`` (N, d), ``target_velocity`` v* (d,), ``masses`` m_i and ``friction``
    D^r_i (a number or N numbers), ``dt`` (control period, default 0.05 s), ``max_steps``
    (default: the paper example's horizon / dt; ``max_cycles`` is PettingZoo's name for it),
    ``render_mode`` (``"human"``, ``"rgb_array"``; ``metadata["render_fps"]`` = round(1/dt), real
    time), ``collision_radius``, ``max_force`` (default 10 N), ``normalize_actions`` (default
    False), ``start_noise`` (default 0.3), ``effort_weight`` (default 0.01), ``collisions``
    (``"constrained"``, the default, or ``"any"``), ``neighbours`` (k, default 0; ``"all"``:
    N − 1) and ``sensing_radius``. ``reset(options=)``
    reads ``initial_positions`` (N, d); an unknown option is ignored with a ``UserWarning``
    naming it (PettingZoo's API test passes one). A bad or unknown argument raises a
    ``formation_envs.errors.FormationError`` (a ``ValueError``) naming it, at construction.
    Positions, velocities, masses, friction, ``dt`` and the like are bounded by
    ``formation_envs.config.MAX_MAGNITUDE`` (1e9, SI units), so a start's float32 observations
    and its energies are always finite.

    **Realistic conditions** (all off by default; docs/conditions.md,
    :mod:`formation_envs.conditions`). ``conditions`` = a benchmark name, a ``Conditions`` or a
    dict; these keywords override its fields. Benchmark names:
CONDITION_BUNDLES.

CONDITION_OPTIONS

    Mismatch draws the plant's m_i, D^r_i per episode (``config.masses/friction`` stay nominal;
    the plant's are ``env.unwrapped.sim``); noise acts on the observations, not the state; a
    removed failed agent is terminated and leaves ``env.agents``, an inert one stays (its actions
    are ignored). The resolved options: ``env.unwrapped.config.conditions``.
    Extra info keys when on: ``saturation`` (fraction of agents at the limit), per agent
    ``applied_force`` and ``saturated``; ``failed_agent`` (−1 before the failure) and per agent
    ``failed``. After a failure H^cl, the errors and ``min_constraint_distance`` count only the
    remaining constraints and agents.

    **Version history (every task).** v0, initial release (0.1.0). Changed without a version bump,
    as the package has not been released yet: a terminated episode is charged the rest of its
    horizon at its worst per-step cost (Rewards, docs/theory.md §9); episodes that reach the horizon
    have the same rewards as before. Also within v0 (formation_envs 0.1.x): the default
    ``max_force`` went from 100 N to 10 N (the tasks' force scale, see Action Space),
    ``normalize_actions``, ``max_cycles``, ``n_agents``, ``dim``, ``collisions``, ``neighbours``
    and ``sensing_radius`` were added, and the ``closest_i``/``closest_j`` infos; the defaults
    keep v0's episodes (``collisions="any"`` is an option rather than a v1, so every published
    table stays comparable). Dynamics, rewards
    and observations are unchanged, every action inside ±10 N acts exactly as before, and
    ``max_force=100`` restores the old space and every old number. Kept as v0 rather than v1 because
    the old default was unusable for learning (random exploration, RLlib's action normalisation,
    TorchRL's TanhNormal, SAC's warm-up and BenchMARL all started at returns of −1e7 to −1e8), the
    paper reproduction is unchanged, and the change is stated where results are published: the
    clipped baseline's rows from random starts move where its start transients exceed 10 N
    (docs/conditions.md).
""".replace(
    "CONDITION_BUNDLES",
    textwrap.fill(
        ", ".join(f"``{name!r}``" for name in BENCHMARK_CONDITIONS),
        92,
        initial_indent="    ",
        subsequent_indent="    ",
    ),
).replace("CONDITION_OPTIONS", conditions_doc())


class FormationParallelEnv(SingleEngineView, RenderMixin, ParallelEnv):
    """Formation tracking with port-Hamiltonian point masses (one of the five tasks)."""

    metadata: dict[str, Any] = {
        "render_modes": ["human", "rgb_array"],
        "render_fps": 20,
        "is_parallelizable": True,
        "name": "formation_v0",
    }

    def __init__(self, task: str, render_mode: str | None = None, **kwargs: Any) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, "
                f"got {render_mode!r}"
            )
        self.config: EnvConfig = make_config(task, **kwargs)
        self.metadata = {
            **self.metadata,
            "name": f"{task}_v0",
            "render_fps": render_fps(self.config.dt),
        }
        self.render_mode = render_mode
        cfg = self.config
        n, d = cfg.n_agents, cfg.dim
        self.possible_agents = [f"agent_{i}" for i in range(n)]
        self.agent_index = {a: i for i, a in enumerate(self.possible_agents)}
        self._n_agents = n
        self.agents: list[str] = []
        self.engine = Engine(cfg, num_envs=1)
        self.layout: ObservationLayout = cfg.layout
        obs_space = spaces.Box(-np.inf, np.inf, (self.layout.size,), np.float32)
        act_space = spaces.Box(-cfg.action_bound, cfg.action_bound, (d,), np.float32)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: act_space for a in self.possible_agents}
        self.state_space = spaces.Box(-np.inf, np.inf, (2 * n * d,), np.float32)
        self._renderer = None

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    # ------------------------------------------------------------------ formation
    @property
    def formation(self):
        return self.config.formation

    # ------------------------------------------------------------------ API
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Array], dict[str, dict]]:
        if seed is not None:
            self.engine.seed(check_seed(seed), 0)
        options = check_reset_options(options, RESET_OPTIONS)
        obs = self.engine.reset(initial_positions=options.get("initial_positions"))[0]
        self.agents = list(self.possible_agents)
        if self._removes:  # a failure at t = 0 removes the agent before the episode starts
            self.agents = self._alive_agents()
        infos = self._infos(self.engine.infos())
        if self.render_mode == "human":
            self.render()
        return self._per_agent(obs), infos

    def step(self, actions: dict[str, Array]):
        if not self.agents:
            if isinstance(actions, dict) and not actions:  # nothing to step (black_death_v3)
                return {}, {}, {}, {}, {}
            raise ResetNeededError(
                "step() called before reset() or on a finished episode; call reset() first"
            )
        result = self.engine.step(self._force(actions)[None])
        obs = self._per_agent(result.observations[0])
        agents = self.agents
        rewards = dict.fromkeys(agents, float(result.rewards[0]))
        terminated, truncated = bool(result.terminated[0]), bool(result.truncated[0])
        terms = dict.fromkeys(agents, terminated)
        truncs = dict.fromkeys(agents, truncated)
        infos = self._infos(result.infos)
        if terminated or truncated:
            self.agents = []
        elif self._removes:  # a removed agent is terminated in the step it fails, then leaves
            alive = set(self._alive_agents())
            for a in self.agents:
                if a not in alive:
                    terms[a] = True
            self.agents = [a for a in self.agents if a in alive]
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terms, truncs, infos

    def state(self) -> Array:
        return self.engine.sim.global_state()[0].astype(np.float32)

    # ------------------------------------------------------------------ helpers
    def _force(self, actions: dict[str, Array]) -> Array:
        """The (N, d) force array from an action dict (shape checked here, values by Engine)."""
        cfg = self.config
        if not isinstance(actions, dict):
            raise ActionError(
                f"actions must be a dict agent -> force, got {type(actions).__name__}"
            )
        all_live = len(self.agents) == self._n_agents
        if all_live and actions.keys() == self.agent_index.keys():
            pass  # the usual case, one set comparison: every agent named, nothing else
        elif len(actions) != len(self.agents) or not all(a in actions for a in self.agents):
            # an agent that has left (removed by a failure) may still be named: ignored (MPE2)
            missing = [a for a in self.agents if a not in actions]
            unknown = [a for a in actions if a not in self.agent_index]
            if missing or unknown:
                raise ActionError(
                    f"actions must name every live agent: missing {missing}, extra {unknown}"
                    f" (agents: {self.possible_agents})"
                )
        if all_live:  # all agents live: stack in agent order
            try:  # no dtype=: a string or complex action must not be converted (O(1) check)
                force = np.array([actions[a] for a in self.possible_agents])
            except (ValueError, TypeError):  # the loop below names the culprit
                force = None
            if (
                force is not None
                and force.dtype.kind in _REAL_KINDS
                and force.shape == (cfg.n_agents, cfg.dim)
            ):
                return force
        force = np.zeros((cfg.n_agents, cfg.dim))
        for a in self.agents:  # dict → array: O(N) bookkeeping, not physics
            u = as_action_array(actions[a], f"action of {a}")
            if u.shape != (cfg.dim,):
                raise ActionError(f"action of {a} must have shape ({cfg.dim},), got {u.shape}")
            force[self.agent_index[a]] = u
        return force

    @property
    def _removes(self) -> bool:
        f = self.config.conditions.failure
        return f is not None and f.mode == "removed"

    def _alive_agents(self) -> list[str]:
        alive = self.engine.alive[0]
        return [a for a in self.possible_agents if alive[self.agent_index[a]]]

    def _per_agent(self, obs: Array) -> dict[str, Array]:
        if len(self.agents) == self._n_agents:  # all live: rows in agent order
            return dict(zip(self.possible_agents, obs, strict=True))
        return {a: obs[self.agent_index[a]] for a in self.agents}

    def _infos(self, infos: dict[str, Array]) -> dict[str, dict]:
        info = {k: float(v[0]) for k, v in infos.items()}
        out = {a: info.copy() for a in self.agents}
        cond = self.config.conditions
        if cond.saturates or cond.fails:  # per-agent actuator and failure state
            eng = self.engine
            alive = eng.alive[0]
            for a in self.agents:  # dict bookkeeping, O(N)
                i = self.agent_index[a]
                out[a]["applied_force"] = eng.applied_force[0, i].copy()
                out[a]["saturated"] = bool(eng.saturated[0, i])
                if cond.fails:
                    out[a]["failed"] = not bool(alive[i])
        return out


def make_env_fns(task: str, doc: str):
    """``raw_env``, ``env`` and ``parallel_env`` constructors for one task module."""

    def parallel_env(**kwargs: Any) -> FormationParallelEnv:
        return FormationParallelEnv(task, **kwargs)

    def raw_env(**kwargs: Any):
        return parallel_to_aec_wrapper(parallel_env(**kwargs))

    def env(**kwargs: Any):
        return parallel_to_aec(parallel_env(**kwargs))

    for fn in (parallel_env, raw_env, env):
        fn.__doc__ = doc + COMMON_DOC
        fn.__module__ = f"formation_envs.{task}_v0"
    return env, parallel_env, raw_env

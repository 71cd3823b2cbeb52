"""The training configuration: one frozen-by-convention dataclass, validated as a whole.

:class:`TrainConfig` is everything that defines a run (saved as ``run.json["config"]``). Its
validation builds the run's env configuration and action map, so a bad task, condition, preset,
episode length, residual scale or hyperparameter is a ``ValueError`` naming the ``train.py``
argument before anything is created on disk.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from formation_envs.config import check_reward
from formation_envs.cost_shares import check_local_weight
from formation_envs.seeding import SEED_LIMIT, check_seed
from formation_rl.action_maps import MODES, make_action_map
from formation_rl.algorithms import ALGOS, check_hparams, resolve_hparams
from formation_rl.baseline import BASES

#: Default budget of the main job (agent-steps); its wall time is measured in
#: docs/training_speed.md.
MAIN_TIMESTEPS = 3_000_000
MAIN_TASK = "distance"
MAIN_CONDITIONS = "hard"
MAIN_ALGO = "ppo"
#: Evaluation episodes (seeds EVAL_SEED …) of the final comparison, and of each curve point.
EVAL_EPISODES = 20
CURVE_EPISODES = 10
EVAL_SEED = 1_000_000
#: Formation copies stepped together (--n-envs) with parameter sharing, their episode phases
#: spread (--stagger, formation_rl.stagger) so that a rollout of ROLLOUT_COPIES episodes' worth
#: of steps (n_steps = ROLLOUT_COPIES · T / N_ENVS per copy) still shows every phase: as many
#: samples and PPO iterations as ROLLOUT_COPIES copies with whole-episode rollouts, at a
#: higher rate (docs/training_speed.md).
N_ENVS = 32
ROLLOUT_COPIES = 8
#: Copies of the centralised route (whole-episode rollouts; its envs cannot be staggered).
N_ENVS_CENTRALISED = ROLLOUT_COPIES
#: torch threads of training unless ``train.py --torch-threads N``: one, because a second thread
#: helps PPO's update only on an idle machine and slows it several-fold on a busy one
#: (docs/training_speed.md).
TORCH_THREADS = 1


def check_torch_threads(threads: Any) -> int:
    """``--torch-threads`` (None: :data:`TORCH_THREADS`) as a positive int; ValueError
    naming it otherwise."""
    n = TORCH_THREADS if threads is None else threads
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"--torch-threads must be a positive integer, got {n!r}")
    return n


#: Formation copy c of a run with --seed k is seeded ENV_SEED_STRIDE · k + c (:func:`env_seed`).
ENV_SEED_STRIDE = 1000


def env_seed(seed: int) -> int:
    """The env seed of run seed k: ENV_SEED_STRIDE · (k mod ⌊2**32 / ENV_SEED_STRIDE⌋), so that
    copy c < ENV_SEED_STRIDE gets env_seed + c < 2**32 (run seeds below 4294967, every
    realistic one, get ENV_SEED_STRIDE · k; those above share the env streams of k mod 4294967
    but not the learner's seed)."""
    return ENV_SEED_STRIDE * (seed % (SEED_LIMIT // ENV_SEED_STRIDE))


def resume_seed(seed: int, steps: int) -> int:
    """The seed of a run seeded k resumed after ``steps`` steps: (k + steps) mod 2**32 (a valid
    seed for every run seed, as SB3 and numpy need)."""
    return (seed + steps) % SEED_LIMIT


#: VecNormalize's bound on a normalised reward, |r / σ_R| ≤ REWARD_CLIP (SB3's default). It also
#: bounds the rest-of-horizon charge of a terminated episode as the learner sees it
#: (scripts/termination_scale.py, docs/rl_benchmark.md); --reward-clip changes it.
REWARD_CLIP = 10.0
#: Weight β of each agent's own share of the cost in its training reward (parameter sharing;
#: formation_envs.cost_shares, docs/theory.md §10), chosen by the learning checks of
#: docs/training_speed.md; runs saved before the option existed used the shared reward, β = 0
#: (TrainConfig.from_dict).
LOCAL_REWARD = 0.5
#: The training reward of each mode (formation_envs ``reward=``, docs/theory.md §12) unless
#: ``--reward``: pure RL learns from the bounded ``"log"`` reward; residual and passive runs keep
#: the honest ``"cost"`` they were always trained on. Evaluations always measure the honest cost.
MODE_REWARDS = {"pure": "log", "residual": "cost", "passive": "cost"}
#: The env options of a ``--barrier`` run (unless ``env_kwargs`` sets them): episodes end at a
#: collision of any two agents, and every agent senses up to BARRIER_NEIGHBOURS others.
BARRIER_ENV = ("collisions", "neighbours")
#: Neighbour slots of a ``--barrier`` run: all other agents up to this many (nearest first).
BARRIER_NEIGHBOURS = 6


@dataclass
class TrainConfig:
    """Everything that defines a run (saved as ``run.json["config"]``)."""

    task: str = MAIN_TASK
    conditions: str | None = MAIN_CONDITIONS
    algo: str = MAIN_ALGO
    mode: str = "residual"
    timesteps: int = MAIN_TIMESTEPS
    seed: int = 0
    n_envs: int | None = None  # None: N_ENVS, or N_ENVS_CENTRALISED with centralised
    centralised: bool = False
    augment: bool = False
    base: str = "paper"  # the gains of u^base (formation_rl.baseline.BASES)
    zero_init: bool = False  # the policy's mean action starts at 0 (algorithms.zero_action_output)
    barrier: bool = False  # u^base with the collision barrier (docs/theory.md §11)
    stagger: bool | None = None  # None: True with parameter sharing
    residual_scale: float | None = None
    tank_capacity: float | None = None
    tank_initial: float | None = None
    reward_clip: float | None = None  # None: REWARD_CLIP
    local_reward: float | None = None  # β (formation_envs.cost_shares); None: LOCAL_REWARD
    reward: str | None = None  # the training reward (formation_envs REWARDS); None: MODE_REWARDS
    preset: str | None = None
    checkpoint_every: int | None = None
    eval_episodes: int = EVAL_EPISODES
    curve_episodes: int = CURVE_EPISODES
    hparams: dict[str, Any] = field(default_factory=dict)
    env_kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from formation_envs.conditions import BENCHMARK_CONDITIONS
        from formation_envs.tasks import TASKS

        if self.task not in TASKS:
            raise ValueError(f"--task: unknown task {self.task!r}; choose from {sorted(TASKS)}")
        if self.conditions is not None and self.conditions not in BENCHMARK_CONDITIONS:
            raise ValueError(
                f"--conditions: unknown conditions {self.conditions!r}; choose from "
                f"{sorted(BENCHMARK_CONDITIONS)} or 'none'"
            )
        if self.algo not in ALGOS:
            raise ValueError(f"--algo must be one of {ALGOS}, got {self.algo!r}")
        if self.mode not in MODES:
            raise ValueError(f"--mode must be one of {MODES}, got {self.mode!r}")
        if self.n_envs is None:
            self.n_envs = N_ENVS_CENTRALISED if self.centralised else N_ENVS
        if self.stagger is None:
            self.stagger = not self.centralised
        for name in ("timesteps", "n_envs", "eval_episodes", "curve_episodes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(
                    f"--{name.replace('_', '-')} must be a positive integer, got {v!r}"
                )
        if self.n_envs > ENV_SEED_STRIDE:
            raise ValueError(
                f"--n-envs must be ≤ {ENV_SEED_STRIDE} (seed layout), got {self.n_envs}"
            )
        self.seed = check_seed(self.seed, "--seed", optional=False)
        if self.checkpoint_every is not None and self.checkpoint_every < 1:
            raise ValueError(f"--checkpoint-every must be ≥ 1, got {self.checkpoint_every}")
        if self.reward_clip is not None and not (
            isinstance(self.reward_clip, (int, float))
            and not isinstance(self.reward_clip, bool)
            and 0 < self.reward_clip < float("inf")
        ):
            raise ValueError(
                f"--reward-clip must be a positive finite number, got {self.reward_clip!r}"
            )
        if self.local_reward is None:  # the default: per-agent shares where there are agents
            self.local_reward = 0.0 if self.centralised else LOCAL_REWARD
        try:
            self.local_reward = check_local_weight(self.local_reward)
        except ValueError as exc:
            raise ValueError(f"--local-reward: {exc}") from None
        if self.local_reward > 0 and self.centralised:
            raise ValueError(
                "--local-reward splits the reward among the agents of the parameter-sharing "
                "env; the centralised learner has one reward: drop --centralised"
            )
        if self.stagger and self.centralised:
            raise ValueError(
                "--stagger spreads the copies of the parameter-sharing env; drop --centralised"
            )
        if self.base not in BASES:
            raise ValueError(f"--base must be one of {BASES}, got {self.base!r}")
        if self.base != "paper" and self.mode == "pure":
            raise ValueError(
                "--base sets the gains of the law the residual rests on: it needs --mode "
                "residual or passive"
            )
        if not isinstance(self.zero_init, bool):
            raise ValueError(f"--zero-init must be true or false, got {self.zero_init!r}")
        if self.augment and self.mode == "pure":
            raise ValueError(
                "--augment appends the baseline force: it needs --mode residual or passive"
            )
        if self.reward is None:
            self.reward = MODE_REWARDS[self.mode]
        if "reward" in self.env_kwargs:
            raise ValueError("give the training reward as --reward, not in env_kwargs")
        try:
            check_reward(self.reward)
        except ValueError as exc:
            raise ValueError(f"--reward: {exc}") from None
        if not isinstance(self.barrier, bool):
            raise ValueError(f"--barrier must be true or false, got {self.barrier!r}")
        if self.barrier:
            if self.mode == "pure":
                raise ValueError(
                    "--barrier adds the collision barrier to the law the residual rests on: "
                    "it needs --mode residual or passive"
                )
            self.env_kwargs = {"collisions": "any", **self.env_kwargs}
            if "neighbours" not in self.env_kwargs:  # all others, up to BARRIER_NEIGHBOURS
                n = self.env_config().n_agents
                self.env_kwargs["neighbours"] = min(n - 1, BARRIER_NEIGHBOURS)
        check_hparams(self.algo, self.hparams)
        env = self.env_config()
        try:
            self.base_gains(env)
        except ValueError as exc:
            raise ValueError(f"--base {self.base}: {exc}") from None
        try:
            self.action_map(env)
        except ValueError as exc:
            msg = str(exc)
            named = [(msg.find(k), k) for k in ("tank_capacity", "tank_initial") if k in msg]
            flag = min(named)[1].replace("_", "-") if named else "residual-scale"
            raise ValueError(f"--{flag}: {msg}") from None

    def base_gains(self, env=None):
        """The :class:`~baselines.passivity.Gains` of this run's u^base (``--base``; ValueError
        when its task and conditions have no tuned gains)."""
        from formation_rl.baseline import base_gains

        return base_gains(self.env_config() if env is None else env, self.base)

    def action_map(self, env=None):
        """The run's :class:`~formation_rl.action_maps.ActionMap` (ValueError if invalid)."""
        env = self.env_config() if env is None else env
        return make_action_map(
            env,
            env.max_force,
            self.mode,
            self.residual_scale,
            self.augment,
            self.tank_capacity,
            self.tank_initial,
        )

    def env_config(self):
        """The validated ``EnvConfig`` of this run's training envs (ValueError naming the
        argument); evaluations measure the honest cost of it (``EnvConfig.honest``)."""
        from formation_envs.config import make_config

        try:
            return make_config(self.task, **self.env_args)
        except ValueError as exc:
            flag = next((f"--{k.replace('_', '-')}" for k in self.env_args if k in str(exc)), "env")
            raise ValueError(f"{flag}: {exc}") from None

    @property
    def env_args(self) -> dict[str, Any]:
        """Keyword arguments of every env of this run (``reward`` only when not the default
        ``"cost"``, so that runs saved before the option have the same ones)."""
        kw = dict(self.env_kwargs)
        if self.reward != "cost":
            kw["reward"] = self.reward
        if self.conditions is not None:
            kw["conditions"] = self.conditions
        if self.preset is not None:
            kw["preset"] = self.preset
        return kw

    @property
    def name(self) -> str:
        cent = "-centralised" if self.centralised else ""
        return (
            f"{self.task}-{self.conditions or 'default'}-{self.algo}-{self.mode}{cent}"
            f"-seed{self.seed}"
        )

    def hyperparameters(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """The effective (algorithm kwargs, policy kwargs): defaults updated by ``--hp``."""
        env = self.env_config()
        per_step = self.n_envs * (1 if self.centralised else env.n_agents)
        return resolve_hparams(
            self.algo,
            self.hparams,
            rollout_steps=self.rollout_steps(int(env.max_steps)),
            per_step=per_step,
            timesteps=self.timesteps,
        )

    def rollout_steps(self, horizon: int) -> int:
        """PPO's default n_steps before the budget cap: one episode T per copy, or with
        staggered copies ⌈ROLLOUT_COPIES · T / n_envs⌉ (at most T, at least 2)."""
        if not self.stagger:
            return horizon
        return max(2, min(horizon, -(-ROLLOUT_COPIES * horizon // self.n_envs)))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """A saved configuration (``run.json["config"]``); one saved before ``local_reward``,
        ``stagger`` or ``reward`` existed was trained on the shared reward (β = 0), without
        staggering, on the honest ``"cost"``; one saved before ``base``/``zero_init`` on the
        paper's gains, without zero init."""
        names = {f.name for f in fields(cls)}
        legacy = {"local_reward": 0.0, "stagger": False, "reward": "cost"}
        return cls(**{**legacy, **{k: v for k, v in d.items() if k in names}})

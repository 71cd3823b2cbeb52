"""A native TorchRL batched environment: ``num_envs`` copies of a task in one :class:`Engine`.

:class:`TorchRLFormationEnv` is a ``torchrl.envs.EnvBase`` with TorchRL's multi-agent layout
(the one ``VmasEnv`` and ``PettingZooWrapper`` use): ``batch_size = (num_envs,)`` and one group
``"agents"`` whose entries have batch shape ``(num_envs, n_agents)``. It steps every copy in one
vectorised :meth:`~formation_envs.engine.Engine.step` call, with no per-copy or per-agent Python
loop, so it needs neither ``PettingZooWrapper`` nor a ``ParallelEnv`` of processes.

Needs the optional extra: ``pip install 'formation-envs[torchrl]'``. ``import formation_envs``
never imports torch; only ``import formation_envs.torchrl`` does.
"""

from __future__ import annotations

from typing import Any

import numpy as np

try:
    import torch
    from tensordict import TensorDict, TensorDictBase
    from torchrl.data import Bounded, Categorical, Composite, Unbounded
    from torchrl.envs import EnvBase
except ImportError as err:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        "formation_envs.torchrl needs torchrl and tensordict: pip install 'formation-envs[torchrl]'"
    ) from err

from formation_envs.config import EnvConfig, make_config
from formation_envs.cost_shares import LocalRewards
from formation_envs.engine import Engine, StepResult
from formation_envs.observation import ObservationLayout
from formation_envs.seeding import check_seed, copy_seed
from formation_envs.vector import _check_num_copies

Array = np.ndarray

#: The group of agents in every tensordict (TorchRL's default name for one homogeneous group).
GROUP = "agents"


class TorchRLFormationEnv(EnvBase):
    """B copies × N agents of one task as a TorchRL multi-agent env (batch size ``(B,)``).

    Keys and shapes (S = ``layout.size``, d the dimension; named observation slices:
    ``env.layout``, as for the other env forms, docs/theory.md §1-§3 for the symbols):

    * ``("agents", "observation")`` ``(B, N, S)`` float32: each agent's local observation.
    * ``("agents", "action")`` ``(B, N, d)`` float32 in [−max_force, max_force]: the force u_i;
      with ``normalize_actions=True`` in [−1, 1], the force being u_i = a_i · max_force (an
      action outside the bounds, NaN or inf raises ``ValueError``; nothing is clipped).
    * ``("agents", "reward")`` ``(B, N, 1)`` float32: the copy's shared reward
      r = −dt · (H^cl + effort_weight · Σ_i |u_i|²), repeated for each agent; with
      ``reward="log"`` the bounded training reward of docs/theory.md §12 (ending on divergence);
      with ``local_reward=β`` > 0 each agent's reward mixes in its own share of the cost
      (:mod:`formation_envs.cost_shares`, as ``SharedPolicyVecEnv(local_reward=β)``).
    * ``"done"``, ``"terminated"``, ``"truncated"`` ``(B, 1)`` bool, and the same under
      ``"agents"`` ``(B, N, 1)``: all agents of a copy end together. Terminated: constraint
      partners closer than ``collision_radius`` or a non-finite state; truncated: ``max_steps``.
    * ``"state"`` ``(B, 2·N·d)`` float32: the global state [q − centroid, q̇ − v*] per copy
      (for centralised critics).
    * ``("info", key)`` ``(B, 1)`` float64: the engine's per-copy info quantities
      (``hamiltonian``, ``formation_error``, … and the conditions' keys when they are on).
    * With a saturating actuator (``force_limit``): ``("agents", "info", "applied_force")``
      ``(B, N, d)`` and ``("agents", "info", "saturated")`` ``(B, N, 1)``. With a
      ``failure`` condition: ``("agents", "mask")`` ``(B, N)`` bool, False for the failed agent
      (it stays in the batch, its actions are ignored; mask it out of losses).

    Episodes end per copy; TorchRL resets the finished copies (``rollout``, collectors) through
    a ``"_reset"`` mask of shape ``(B, 1)`` (``("agents", "_reset")`` is accepted too).

    Pictures: :meth:`render` returns an RGB frame of one copy (VMAS's signature), which
    BenchMARL's and TorchRL's video loggers record (needs the ``render`` extra).

    Seeding: ``set_seed(seed)`` (or ``seed=``) restarts copy k's stream from ``seed + k``, so
    copy k equals ``<task>_v0.parallel_env(...)`` reset with ``seed + k`` and given the same
    actions, across its automatic resets too (the single env's next ``reset()`` without a seed).
    A seed is an integer in [0, 2**32) (:mod:`formation_envs.seeding`); copy seeds wrap around,
    (``seed + k``) mod 2**32.

    Args:
        task: task name (``"distance"`` …).
        num_envs: number of copies B.
        device: where the tensordicts live (the physics runs in numpy on the CPU).
        seed: if given, ``set_seed(seed)`` at construction.
        local_reward: β ∈ [0, 1], the weight of each agent's own cost share in its reward.
        **env_kwargs: the task's keyword arguments (as for ``<task>_v0.parallel_env``).
    """

    def __init__(
        self,
        task: str,
        num_envs: int,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        local_reward: float = 0.0,
        **env_kwargs: Any,
    ) -> None:
        if env_kwargs.get("render_mode") is not None:
            raise ValueError(
                "TorchRLFormationEnv takes no render_mode: call env.render(mode='rgb_array', "
                "env_index=k) for a frame of copy k"
            )
        env_kwargs.pop("render_mode", None)
        b = _check_num_copies(num_envs, "num_envs")
        self.task = task
        self.config: EnvConfig = make_config(task, **env_kwargs)
        self.engine = Engine(self.config, b)
        self._rewards = LocalRewards(self.config, local_reward)
        self.layout: ObservationLayout = self.engine.layout
        self.n_agents = self.config.n_agents
        self.agent_names = [f"agent_{i}" for i in range(self.n_agents)]
        #: TorchRL's group map: one group holding every agent.
        self.group_map = {GROUP: list(self.agent_names)}
        super().__init__(device=device, batch_size=torch.Size((b,)))
        self._renderer = None
        self.engine.reset()  # a valid state before the first reset (and the info keys)
        self._info_keys = tuple(self.engine.infos())
        self._make_specs()
        if seed is not None:
            self.set_seed(seed)

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        cfg, dev = self.config, self.device
        b, n, d = self.num_envs, self.n_agents, cfg.dim
        agents_shape = (b, n)

        def flag(*shape: int) -> Categorical:
            return Categorical(n=2, shape=shape, dtype=torch.bool, device=dev)

        group_obs = Composite(
            observation=Unbounded((b, n, self.layout.size), dtype=torch.float32, device=dev),
            shape=agents_shape,
        )
        cond = cfg.conditions
        if cond.fails:
            group_obs["mask"] = flag(b, n)
        if cond.saturates:
            group_obs["info"] = Composite(
                applied_force=Unbounded((b, n, d), dtype=torch.float32, device=dev),
                saturated=flag(b, n, 1),
                shape=agents_shape,
            )
        info = Composite(
            {k: Unbounded((b, 1), dtype=torch.float64, device=dev) for k in self._info_keys},
            shape=(b,),
        )
        self.full_observation_spec = Composite(
            {
                GROUP: group_obs,
                "state": Unbounded((b, 2 * n * d), dtype=torch.float32, device=dev),
                "info": info,
            },
            shape=(b,),
        )
        bound = cfg.action_bound  # 1 with normalize_actions, else max_force
        action = Bounded(-bound, bound, (b, n, d), dtype=torch.float32, device=dev)
        self.full_action_spec = Composite(
            {GROUP: Composite(action=action, shape=agents_shape)}, shape=(b,)
        )
        reward = Unbounded((b, n, 1), dtype=torch.float32, device=dev)
        self.full_reward_spec = Composite(
            {GROUP: Composite(reward=reward, shape=agents_shape)}, shape=(b,)
        )
        ends = ("done", "terminated", "truncated")
        self.full_done_spec = Composite(
            {
                **{k: flag(b, 1) for k in ends},
                GROUP: Composite({k: flag(b, n, 1) for k in ends}, shape=agents_shape),
            },
            shape=(b,),
        )

    @property
    def num_envs(self) -> int:
        """B, the number of copies."""
        return self.engine.num_envs

    @property
    def positions(self) -> Array:
        """True positions q of every copy, ``(B, N, d)`` numpy (ground truth)."""
        return self.engine.sim.q.copy()

    @property
    def velocities(self) -> Array:
        """True velocities q̇ of every copy, ``(B, N, d)`` numpy (ground truth)."""
        return self.engine.sim.qdot.copy()

    # ------------------------------------------------------------------ pictures
    def render(self, mode: str = "rgb_array", env_index: int = 0) -> Array:
        """An RGB frame ``(H, W, 3)`` uint8 of copy ``env_index``: agents, constraint edges
        coloured by their error, the target shape (as the other forms' ``rgb_array``)."""
        if mode != "rgb_array":
            raise ValueError(f"TorchRLFormationEnv renders mode='rgb_array' only, got {mode!r}")
        if isinstance(env_index, bool) or not isinstance(env_index, int | np.integer):
            raise TypeError(f"env_index must be an int, got {env_index!r}")
        if not 0 <= env_index < self.num_envs:
            raise ValueError(f"env_index must be in [0, {self.num_envs}), got {env_index}")
        if self._renderer is None:
            from formation_envs.render import FormationRenderer

            self._renderer = FormationRenderer(self.config.formation, "rgb_array")
        eng, k = self.engine, int(env_index)
        t = int(eng.steps[k]) * self.config.dt
        return self._renderer.draw(eng.sim.q[k], self.config.target_velocity, t)

    def close(self, *, raise_if_closed: bool = True) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close(raise_if_closed=raise_if_closed)

    # ------------------------------------------------------------------ EnvBase API
    def _set_seed(self, seed: int | None) -> None:
        """Restart copy k's RNG stream from (``seed + k``) mod 2**32 (fresh entropy for
        ``None``)."""
        seed = check_seed(seed)
        for k in range(self.num_envs):  # B stream objects, not physics
            self.engine.seed(None if seed is None else copy_seed(seed, k), k)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        if kwargs:
            raise ValueError(f"unknown reset arguments {sorted(kwargs)}; there are none")
        mask = self._reset_mask(tensordict)
        if mask is None or mask.all():
            self.engine.reset()
        elif mask.any():
            self.engine.reset(indices=np.flatnonzero(mask))
        eng = self.engine
        not_done = np.zeros(self.num_envs, dtype=bool)
        return self._tensordict(eng.last_obs, None, not_done, not_done, eng.infos())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get((GROUP, "action"))
        force = action.detach().to("cpu").numpy()
        res: StepResult = self.engine.step(force)
        return self._tensordict(
            res.observations, self._rewards(self.engine, res), res.terminated, res.truncated,
            res.infos,
        )  # fmt: skip

    # ------------------------------------------------------------------ helpers
    def _reset_mask(self, tensordict: TensorDictBase | None) -> Array | None:
        """(B,) bool: copies asked to reset by ``"_reset"`` or ``("agents", "_reset")``."""
        if tensordict is None:
            return None
        masks = [tensordict.get(key, None) for key in ("_reset", (GROUP, "_reset"))]
        masks = [m for m in masks if m is not None]
        if not masks:
            return None
        out = np.zeros(self.num_envs, dtype=bool)
        for m in masks:  # at most two keys
            m = m.detach().to("cpu").numpy().astype(bool)
            out |= m.reshape(self.num_envs, -1).any(axis=1)
        return out

    def _tensordict(
        self,
        obs: Array,
        rewards: Array | None,
        terminated: Array,
        truncated: Array,
        infos: dict[str, Array],
    ) -> TensorDictBase:
        """The step (or reset, ``rewards=None``) tensordict from the engine's batched arrays."""
        eng, cfg, dev = self.engine, self.config, self.device
        b, n = self.num_envs, self.n_agents

        def tensor(x: Array) -> torch.Tensor:  # a copy: never share memory with the engine
            return torch.from_numpy(np.array(x, copy=True)).to(dev)

        done = terminated | truncated
        ends = np.stack([done, terminated, truncated])[:, :, None]  # (3, B, 1)
        ends_t = tensor(ends)
        agent_ends = tensor(np.broadcast_to(ends[:, :, None, :], (3, b, n, 1)))
        group = {
            "observation": tensor(obs),
            "done": agent_ends[0],
            "terminated": agent_ends[1],
            "truncated": agent_ends[2],
        }
        if rewards is not None:
            r = rewards.astype(np.float32).reshape(b, n, 1)
            group["reward"] = tensor(r)
        cond = cfg.conditions
        if cond.fails:
            group["mask"] = tensor(eng.alive)
        if cond.saturates:
            group["info"] = TensorDict(
                applied_force=tensor(eng.applied_force.astype(np.float32)),
                saturated=tensor(eng.saturated[:, :, None]),
                batch_size=(b, n),
                device=dev,
            )
        info = np.stack([np.asarray(infos[k], dtype=np.float64) for k in self._info_keys], 1)
        info_t = tensor(info[:, :, None])  # (B, K, 1)
        return TensorDict(
            {
                GROUP: TensorDict(group, batch_size=(b, n), device=dev),
                "done": ends_t[0],
                "terminated": ends_t[1],
                "truncated": ends_t[2],
                "state": tensor(eng.sim.global_state().astype(np.float32)),
                "info": TensorDict(
                    {k: info_t[:, i] for i, k in enumerate(self._info_keys)},
                    batch_size=(b,),
                    device=dev,
                ),
            },
            batch_size=(b,),
            device=dev,
        )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(task={self.task!r}, num_envs={self.num_envs}, "
            f"n_agents={self.n_agents}, device={self.device})"
        )

"""gymnasium registration: ``formation_envs/<Task>-v0`` for every task (centralised view).

``gym.make(id, **kwargs)`` builds :class:`~formation_envs.gym_env.FormationGymEnv` inside
gymnasium's ``TimeLimit`` at the env's own ``max_steps`` (``max_steps=``, ``max_cycles=``, or
the default horizon / ``dt``), so ``gym.make(id, max_steps=1000)`` gives 1000-step episodes and
``env.spec.max_episode_steps`` is that length. The registered spec has no
``max_episode_steps`` of its own: the entry point sets the limit, because only it sees the
kwargs. ``gym.make(id, max_episode_steps=M)`` adds gymnasium's own outer limit M as usual.
In a worker process started with the "spawn" method (``SubprocVecEnv``, ``AsyncVectorEnv``),
use ``gym.make("formation_envs:formation_envs/Distance-v0")``: gymnasium imports the module
before the ``:``, which registers the ids.
"""

from __future__ import annotations

from typing import Any

from gymnasium.envs.registration import register, registry
from gymnasium.wrappers import TimeLimit

from formation_envs.errors import UnknownArgumentError
from formation_envs.gym_env import FormationGymEnv

#: gymnasium id -> task name; tests iterate over this table.
GYM_IDS: dict[str, str] = {
    "formation_envs/Displacement-v0": "displacement",
    "formation_envs/Distance-v0": "distance",
    "formation_envs/Bearing-v0": "bearing",
    "formation_envs/Angle-v0": "angle",
    "formation_envs/Heterogeneous-v0": "heterogeneous",
}


def make_registered(task: str, frameskip: Any = None, **kwargs: Any) -> TimeLimit:
    """The entry point of ``formation_envs/<Task>-v0``: ``TimeLimit(FormationGymEnv(task,
    **kwargs), max_steps)``.

    ``frameskip`` (which TorchRL's ``GymEnv`` passes to every env) is refused with the
    ``TypeError`` wording TorchRL recognises, so ``GymEnv`` drops it and repeats actions itself
    (its ``frame_skip``); the env holds each force for ``dt`` already.
    """
    if frameskip is not None:
        raise UnknownArgumentError(
            f"the {task} task got an unexpected keyword argument 'frameskip': it holds each "
            "force for dt; use a larger dt= (or TorchRL's frame_skip, which GymEnv applies "
            "itself)"
        )
    env = FormationGymEnv(task, **kwargs)
    return TimeLimit(env, env.config.max_steps)


#: gym.make reads the entry point's render modes (its render-mode checks and wrappers).
make_registered.metadata = FormationGymEnv.metadata  # type: ignore[attr-defined]


def register_all() -> None:
    for env_id, task in GYM_IDS.items():
        if env_id not in registry:
            register(
                id=env_id,
                entry_point="formation_envs.registration:make_registered",
                # gym.make_vec(id, num_envs, vectorization_mode="vector_entry_point"): one engine
                vector_entry_point="formation_envs.vector:FormationVectorEnv",
                kwargs={"task": task},
                disable_env_checker=False,
            )

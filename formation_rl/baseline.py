"""The baseline u^base of residual RL: the paper's passivity controller for an env config.

The one place the learning code builds :class:`~baselines.PassivityController` (wrappers,
trained-policy adapter, training evaluation, staggered starts), from an env configuration and
observation layout rather than from a live env, so every env form (PettingZoo, gymnasium,
batched VecEnv) and a saved run share one construction. The base law's gains are the paper's
(``base="paper"``) or those tuned for the task and benchmark conditions (``base="tuned"``:
``Gains.tuned``, :mod:`baselines.tuned`).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from gymnasium import spaces

from baselines.passivity import Gains, PassivityController

#: The gains a residual can rest on: the paper's, or the tuned ones of ``baselines.tuned``.
BASES = ("paper", "tuned")


def base_gains(config, base: str = "paper") -> Gains:
    """The :class:`Gains` of base law ``base`` for ``config`` (an ``EnvConfig``); ValueError
    naming what is missing when ``config``'s task and conditions have no tuned gains."""
    if base not in BASES:
        raise ValueError(f"base must be one of {BASES}, got {base!r}")
    if base == "paper":
        return Gains()
    from baselines.tuned import condition_name, tuned_gains

    return tuned_gains(config.task.name, condition_name(config))


def baseline_controller(
    config,
    layout=None,
    bound: float | None = None,
    base: str | Gains = "paper",
    barrier: bool = False,
) -> PassivityController:
    """The paper's controller u^base for ``config`` (an ``EnvConfig``) with the gains of
    ``base``, clipped to ±ū; ``barrier``: with the collision barrier served first
    (docs/theory.md §11; ``config`` must have neighbour slots).

    Args:
        config: the env configuration (agents, dimension, formation, gains' targets).
        layout: its observation layout (default: the one the envs build for ``config``).
        bound: ū, the force bound (N) the output is clipped to (default ``config.max_force``).
        base: its gains: ``"paper"`` or ``"tuned"`` (:func:`base_gains` of ``config``), or
            :class:`Gains` (a saved run's, whatever env it is played on).
    """
    gains = base if isinstance(base, Gains) else base_gains(config, base)
    if layout is None:
        layout = config.layout
    bound = float(config.max_force) if bound is None else float(bound)
    n, d = config.n_agents, config.dim
    box = spaces.Box(-bound, bound, (d,), np.float32)
    source = SimpleNamespace(  # the attributes PassivityController reads from an env
        config=config,
        layout=layout,
        possible_agents=[f"agent_{i}" for i in range(n)],
        action_space=lambda agent: box,
    )
    return PassivityController(source, gains, saturate=True, barrier=barrier)

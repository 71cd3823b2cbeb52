"""Seeds: the one rule every form of the package applies.

A seed is a Python or numpy integer in [0, 2**32) (:data:`SEED_LIMIT`; the range of numpy's
legacy ``np.random.seed``, torch's and SB3's seeding alike), or ``None`` for fresh entropy.
Anything else (a bool, float, string, list, negative number or one ≥ 2**32) is a
:class:`~formation_envs.errors.ConfigError` naming the argument.

A batched form seeded s seeds copy c with :func:`copy_seed` = (s + c) mod 2**32, so every
s in range is accepted for any number of copies; copy c then equals a single env reset with
that seed (s + c itself whenever s + c < 2**32).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from formation_envs.errors import ArgumentTypeError, ConfigError

#: Seeds are integers in [0, SEED_LIMIT).
SEED_LIMIT = 2**32


def check_seed(seed: Any, name: str = "seed", optional: bool = True) -> int | None:
    """``seed`` as an ``int`` in [0, 2**32), or ``None`` if ``optional``; ConfigError naming
    ``name`` otherwise (an :class:`~formation_envs.errors.ArgumentTypeError`, also a
    ``TypeError``, for a non-integer)."""
    if seed is None and optional:
        return None
    expected = f"an integer in [0, 2**32){' or None' if optional else ''}"
    if isinstance(seed, bool | np.bool_) or not isinstance(seed, int | np.integer):
        raise ArgumentTypeError(f"{name} must be {expected}, got {seed!r} ({type(seed).__name__})")
    if not 0 <= seed < SEED_LIMIT:
        raise ConfigError(f"{name} must be {expected}, got {seed}")
    return int(seed)


def copy_seed(seed: int, copy: int) -> int:
    """The seed of copy ``copy`` of a batched form seeded ``seed``: (seed + copy) mod 2**32."""
    return (seed + copy) % SEED_LIMIT

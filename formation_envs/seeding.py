"""Seeds: the one rule every form of the package applies.

A seed is a Python or numpy integer in [0, 2**32) (:data:`SEED_LIMIT`; the range of numpy's
legacy ``np.random.seed``, torch's and SB3's seeding alike), or ``None`` for fresh entropy.
Anything else (a bool, float, string, list, negative number or one ≥ 2**32) is a
:class:`~formation_envs.errors.ConfigError` naming the argument.

A batched form seeded s seeds copy c with :func:`copy_seed` = (s + c) mod 2**32, so every
s in range is accepted for any number of copies; copy c then equals a single env reset with
that seed (s + c itself whenever s + c < 2**32).

The conditions' per-step draws come from a counter-based stream (:func:`stream_normals`):
each copy draws one 64-bit key from its own generator at reset, and the normals of its
step t are a pure function of (key, t), computed inside the compiled step with no state
of numpy's generators touched.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from formation_envs.errors import ArgumentTypeError, ConfigError
from formation_envs.jit import njit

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


_GAMMA = np.uint64(0x9E3779B97F4A7C15)  # SplitMix64's increment, 2⁶⁴/φ
_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_S11, _S27, _S30, _S31 = np.uint64(11), np.uint64(27), np.uint64(30), np.uint64(31)


@njit(inline="always")
def _splitmix(key: np.uint64, n: np.uint64) -> np.uint64:
    """Output n of SplitMix64 seeded with ``key``: the finaliser of key + (n + 1)·γ (mod 2⁶⁴)."""
    z = key + (n + np.uint64(1)) * _GAMMA
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@njit(inline="always")
def _uniform(x: np.uint64) -> float:
    """u = (⌊x / 2¹¹⌋ + ½) · 2⁻⁵³ ∈ (0, 1): never 0, so log u is finite."""
    return (np.float64(x >> _S11) + 0.5) * (1.0 / 9007199254740992.0)


@njit
def stream_normals(keys, counters, out) -> None:
    """Row b of ``out`` (B, m) ← the m standard normals of step ``counters[b]`` of the stream
    ``keys[b]`` (uint64): Box–Muller z = √(−2 ln u₁)·(cos 2πu₂, sin 2πu₂) on the SplitMix64
    outputs 2P·t + 2p, 2P·t + 2p + 1 (P = ⌈m/2⌉ pairs a step), so any step is drawn directly."""
    m = out.shape[1]
    pairs = (m + 1) // 2
    for b in range(out.shape[0]):
        key = keys[b]
        base = np.uint64(counters[b]) * np.uint64(2 * pairs)
        for p in range(pairs):
            n = base + np.uint64(2 * p)
            u1 = _uniform(_splitmix(key, n))
            u2 = _uniform(_splitmix(key, n + np.uint64(1)))
            r = np.sqrt(-2.0 * np.log(u1))
            out[b, 2 * p] = r * np.cos(2.0 * np.pi * u2)
            if 2 * p + 1 < m:
                out[b, 2 * p + 1] = r * np.sin(2.0 * np.pi * u2)


def stream_key(rng: np.random.Generator) -> np.uint64:
    """A copy's stream key for one episode: one uint64 drawn from its own generator."""
    return rng.integers(0, 2**64, dtype=np.uint64)

"""Batched helpers shared by the constraint types: gather, scatter, projections.

Every kernel takes positions ``q`` shaped ``(B, N, d)`` (``B`` formations at once) and works on
index arrays, so one call costs O(B·(N + E)) with no per-agent Python loop.
"""

from __future__ import annotations

import numpy as np

Array = np.ndarray

#: Below this length an edge has no defined bearing (and a vertex no defined angle).
TINY = 1e-12

try:  # ``np.einsum`` without its Python wrapper: with ``optimize=False`` (the default) the
    # wrapper calls exactly this, so the numbers are the same; it saves ~1 µs per call (H6)
    from numpy._core.multiarray import c_einsum as einsum
except ImportError:  # pragma: no cover - other numpy layouts
    einsum = np.einsum


def scatter_add(values: Array, index: Array, n_agents: int) -> Array:
    """``out[b, i] = Σ_{k: index[k] = i} values[b, k]`` for ``values`` of shape ``(B, K, d)``."""
    bsz, k, d = values.shape
    if k == 0:
        return np.zeros((bsz, n_agents, d))
    flat = (np.arange(bsz)[:, None] * n_agents + index[None, :]).ravel()
    out = np.empty((bsz * n_agents, d))
    vals = values.reshape(bsz * k, d)
    for axis in range(d):  # d ≤ 3: a loop over coordinates, not agents
        out[:, axis] = np.bincount(flat, weights=vals[:, axis], minlength=bsz * n_agents)
    return out.reshape(bsz, n_agents, d)


def norm(x: Array) -> Array:
    """|x| over the last axis."""
    return np.sqrt(einsum("...i,...i->...", x, x))


def row_sum(x: Array) -> Array:
    """``np.sum(x, axis=1)`` for (B, K), bit for bit. numpy sums fewer than 8 numbers left to
    right, so for many short rows adding column by column gives the same numbers, faster."""
    bsz, k = x.shape
    if bsz < 64 or not 1 < k < 8:
        return np.add.reduce(x, axis=1)  # = x.sum(axis=1), without the method's wrapper
    out = x[:, 0] + x[:, 1]
    for j in range(2, k):  # fewer than 8 columns, each vectorised over the batch
        out += x[:, j]
    return out


def gather(q: Array, index: Array) -> Array:
    """``q[:, index]`` as a C-contiguous ``(B, K, d)`` array (``np.take``: faster than fancy
    indexing, and its layout does not depend on B, so later reductions are the same per row
    whatever the batch size)."""
    return q.take(index, axis=1)


def project(s: Array, x: Array) -> Array:
    """``P_s x = x − s (sᵀx)`` for batched unit vectors ``s``."""
    return x - s * einsum("...i,...i->...", s, x)[..., None]


def unit(x: Array) -> Array:
    """x/|x| over the last axis (``np.linalg.norm``; |x| floored at :data:`TINY`)."""
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), TINY)


def format_numbers(value: object) -> str:
    """A target for error messages: numbers as ``%.4g``, sequences and arrays as ``(a, b)``,
    anything else (a string, a wrong type) as its ``repr``; never raises."""
    if value is None:
        return "None"
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return repr(value)
    if arr.ndim == 0:
        return f"{float(arr):.4g}"
    return "(" + ", ".join(f"{x:.4g}" for x in arr.ravel()) + ")"


def as_scalar(value: object) -> float | None:
    """``value`` as a float if it is one number (int, float, 0-d array), else None."""
    if isinstance(value, bool | str | bytes) or np.ndim(value) != 0:
        return None
    try:
        return float(value)
    except (TypeError, ValueError):
        return None

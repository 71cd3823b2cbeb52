"""Proximity between any two agents: the closest pair and each agent's nearest neighbours.

Constraints relate only some agents; collisions and the collision barrier (docs/theory.md §11)
concern every pair. Batched over copies: positions ``q`` and velocities ``q̇`` are ``(B, N, d)``.

* :func:`closest_pairs`: per copy the smallest distance between two present agents and their
  indices (i < j), the ``min_distance``/``closest_i``/``closest_j`` infos;
* :func:`neighbour_block`: agent i's ``k`` nearest other agents within the sensing radius ρ,
  nearest first, as [mask, r, w] per slot with r = q_j − q_i and w = q̇_j − q̇_i (the frame of the
  constraint slots, ``formation_envs.observation``); a slot without an agent is all zeros.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

Array = np.ndarray


@lru_cache(maxsize=64)
def _pairs(n: int) -> tuple[Array, Array]:
    """The unordered pairs (i < j) of n agents, row-major."""
    i, j = np.triu_indices(n, k=1)
    return i, j


def closest_pairs(q: Array, present: Array | None = None) -> tuple[Array, Array, Array]:
    """``(distance (B,), i (B,), j (B,))``: the closest two agents of each copy among the
    ``present`` ones (``(B, N)`` bool, default all); +inf and (−1, −1) where fewer than two are."""
    q = np.asarray(q, dtype=float)
    b, n = q.shape[:2]
    i, j = _pairs(n)
    if not i.size:
        return np.full(b, np.inf), np.full(b, -1), np.full(b, -1)
    diff = q[:, j] - q[:, i]
    dist2 = np.einsum("bpi,bpi->bp", diff, diff)
    if present is not None:
        dist2 = np.where(present[:, i] & present[:, j], dist2, np.inf)
    best = np.argmin(dist2, axis=1)
    d2 = np.take_along_axis(dist2, best[:, None], axis=1)[:, 0]
    found = np.isfinite(d2)
    return np.sqrt(d2), np.where(found, i[best], -1), np.where(found, j[best], -1)


def neighbour_block(
    q: Array, qdot: Array, k: int, radius: float, present: Array | None = None
) -> Array:
    """Each agent's ``k`` nearest other present agents within ``radius``: ``(B, N, k, 1 + 2d)``
    rows [mask, r (d), w (d)], nearest first (ties: the lower index), zero rows where none."""
    q, qdot = np.asarray(q, dtype=float), np.asarray(qdot, dtype=float)
    b, n, d = q.shape
    out = np.zeros((b, n, k, 1 + 2 * d))
    if k == 0 or n < 2:
        return out
    rel = q[:, None, :, :] - q[:, :, None, :]  # rel[b, i, j] = q_j − q_i
    dist2 = np.einsum("bijc,bijc->bij", rel, rel)
    dist2[:, np.arange(n), np.arange(n)] = np.inf
    if present is not None:
        dist2 = np.where(present[:, None, :], dist2, np.inf)
    order = np.argsort(dist2, axis=2, kind="stable")[:, :, :k]  # (B, N, k)
    near = np.take_along_axis(dist2, order, axis=2)
    seen = (near <= radius * radius) & np.isfinite(near)  # ρ = inf: still not oneself
    if present is not None:
        seen &= present[:, :, None]  # a removed agent senses nothing
    idx = order[..., None]
    r = np.take_along_axis(rel, idx, axis=2)
    w = np.take_along_axis(qdot[:, None, :, :] - qdot[:, :, None, :], idx, axis=2)
    out[..., 0] = seen
    out[..., 1 : 1 + d] = np.where(seen[..., None], r, 0.0)
    out[..., 1 + d :] = np.where(seen[..., None], w, 0.0)
    return out

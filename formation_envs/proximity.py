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

import numpy as np

from formation_envs.jit import njit

Array = np.ndarray


def closest_pairs(q: Array, present: Array | None = None) -> tuple[Array, Array, Array]:
    """``(distance (B,), i (B,), j (B,))``: the closest two agents of each copy among the
    ``present`` ones (``(B, N)`` bool, default all); +inf and (−1, −1) where fewer than two are.
    Ties go to the first pair in row-major order; a NaN distance never counts."""
    q = np.ascontiguousarray(q, dtype=float)
    b = q.shape[0]
    dist, pair = np.empty(b), np.empty((b, 2), dtype=np.int64)
    mask = np.ones((1, 1), dtype=np.bool_) if present is None else np.asarray(present, bool)
    _closest(q, mask, present is not None, dist, pair)
    return dist, pair[:, 0], pair[:, 1]


@njit
def _closest(q, present, use_present, dist, pair):
    """The all-pairs scan of :func:`closest_pairs`, one copy at a time."""
    nb, n, d = q.shape
    for b in range(nb):
        best, bi, bj = np.inf, -1, -1
        for i in range(n):
            if use_present and not present[b, i]:
                continue
            for j in range(i + 1, n):
                if use_present and not present[b, j]:
                    continue
                s = 0.0
                for c in range(d):
                    x = q[b, j, c] - q[b, i, c]
                    s += x * x
                if s < best:
                    best, bi, bj = s, i, j
        dist[b] = np.sqrt(best)
        pair[b, 0], pair[b, 1] = bi, bj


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
    r = np.take_along_axis(rel, order[..., None], axis=2)
    w = qdot[np.arange(b)[:, None, None], order] - qdot[:, :, None, :]  # q̇_j − q̇_i, (B, N, k, d)
    out[..., 0] = seen
    out[..., 1 : 1 + d] = np.where(seen[..., None], r, 0.0)
    out[..., 1 + d :] = np.where(seen[..., None], w, 0.0)
    return out

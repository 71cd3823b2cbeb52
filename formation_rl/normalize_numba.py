"""The optional numba fast path of :class:`formation_rl.normalize.FastVecNormalize` for a
batch of float32 observations (``pip install 'formation-envs[fast]'``): the batch moments and
the normalisation, each in one compiled call, SB3's (numpy's) numbers bit for bit.

* :func:`moments`: m = np.mean(x, 0) and v = np.var(x, 0) of x (n, k) float32: float32 sums
  over the rows from 0 in row order (numpy's reduction over the outer axis), each divided by n
  in float64 and rounded to float32 (numpy divides a float32 sum by its intp count so);
  v about the float32 m, of the float32 squares (x − m)².
* :func:`moments` of a float64 vector x (n,) (the discounted returns R): numpy's pairwise
  sums (:func:`formation_envs.kernels_numba._pairwise`) of x and of (x − m)², each divided by n.
* :func:`normalize`: õ = float32(clip((float64(o) − μ) / den, ±c)) with den = √(σ² + ε) as
  numpy computes it; NaN stays NaN, as in ``np.clip``.

tests/formation_rl/test_normalize.py compares both with numpy's on batches of several sizes.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from formation_envs.kernels_numba import _pairwise

Array = np.ndarray


@njit(cache=True)
def _moments(x, mean, var):
    n, k = x.shape
    acc = np.zeros(k, np.float32)
    for i in range(n):
        for j in range(k):
            acc[j] = acc[j] + x[i, j]
    for j in range(k):
        mean[j] = np.float32(np.float64(acc[j]) / n)
        acc[j] = np.float32(0.0)
    for i in range(n):
        for j in range(k):
            d = x[i, j] - mean[j]
            acc[j] = acc[j] + d * d
    for j in range(k):
        var[j] = np.float32(np.float64(acc[j]) / n)


@njit(cache=True)
def _moments_1d(x):
    n = x.shape[0]
    mean = _pairwise(x, 0, n) / n
    sq = np.empty(n)
    for i in range(n):
        d = x[i] - mean
        sq[i] = d * d
    return mean, _pairwise(sq, 0, n) / n


def moments(x: Array) -> tuple[Array, Array] | tuple[np.float64, np.float64]:
    """(np.mean(x, 0), np.var(x, 0)) of a C-contiguous float32 batch ``x`` (n ≥ 1, k), or of
    a float64 vector (n ≥ 1,) (then two float64 scalars, as numpy returns)."""
    if x.ndim == 1:
        mean, var = _moments_1d(x)
        return np.float64(mean), np.float64(var)
    mean = np.empty(x.shape[1], np.float32)
    var = np.empty(x.shape[1], np.float32)
    _moments(x, mean, var)
    return mean, var


@njit(cache=True)
def _normalize(obs, mean, den, clip, out):
    n, k = obs.shape
    for i in range(n):
        for j in range(k):
            y = (np.float64(obs[i, j]) - mean[j]) / den[j]
            if y < -clip:
                y = -clip
            elif y > clip:
                y = clip
            out[i, j] = np.float32(y)


def normalize(obs: Array, mean: Array, den: Array, clip: float) -> Array:
    """float32(clip((o − μ) / den, ±clip)) of a C-contiguous float32 batch (n, k)."""
    out = np.empty(obs.shape, np.float32)
    _normalize(obs, mean, den, float(clip), out)
    return out

"""The optional numba fast path of :class:`formation_rl.normalize.FastVecNormalize` for a
batch of float32 observations and its float64 rewards (``pip install 'formation-envs[fast]'``):
the batch moments, SB3's running update and the normalisation, a whole training step in one
compiled call, SB3's (numpy's) numbers bit for bit.

* :func:`moments`: m = np.mean(x, 0) and v = np.var(x, 0) of x (n, k) float32: float32 sums
  over the rows from 0 in row order (numpy's reduction over the outer axis), each divided by n
  in float64 and rounded to float32 (numpy divides a float32 sum by its intp count so);
  v about the float32 m, of the float32 squares (x − m)².
* :func:`moments` of a float64 vector x (n,) (the discounted returns R): numpy's pairwise
  sums (:func:`formation_envs.kernels_numba._pairwise`) of x and of (x − m)², each divided by n.
* :func:`update`: SB3's ``RunningMeanStd.update_from_moments`` of (μ, σ², c) with those
  moments of a batch of n, operation by operation in numpy's dtypes: δ = m − μ,
  μ' = μ + δ·n / (c + n), σ²' = ((σ²·c + float32(v·float32(n))) + δ²·c·n / (c + n)) / (c + n)
  (v·n of the float32 v is a float32 product); the count c' = n + c stays SB3's Python sum.
* :func:`normalize`: õ = float32(clip((float64(o) − μ) / den, ±c)) with den = √(σ² + ε) as
  numpy computes it.
* :func:`train_step`, a training step of ``VecNormalize`` in one call: :func:`update` of the
  observation statistics, õ with the new μ', σ²'; R' = γR + r, :func:`update` of R's
  statistics with R', r̃ = float32(clip(r / √(σ²_R' + ε), ±c)) (or float32(r) unnormalised),
  and R' ← 0 where done.
* the kernels use numpy's error model (x / 0 is ±inf or NaN, as numpy's, not an exception),
  which also lets LLVM vectorise the divisions (no fastmath: no FMA, no reassociation).
* clip is numpy's loop for constant bounds (y < lo → lo, then y > hi → hi): NaN stays NaN.

tests/formation_rl/test_normalize.py compares them with numpy's and SB3's on batches of
several sizes, and whole rollouts with SB3's ``VecNormalize``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit

from formation_envs.kernels_numba import _pairwise

Array = np.ndarray


@njit(cache=True, error_model="numpy")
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


@njit(cache=True, error_model="numpy")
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


@njit(cache=True, error_model="numpy")
def _clip(y, lo, hi):
    """np.clip(y, lo, hi) as numpy's loop with constant bounds (a NaN bound: lo if NaN, else
    hi)."""
    if np.isnan(lo):
        return lo
    if np.isnan(hi):
        return hi
    if y < lo:
        y = lo
    if y > hi:
        y = hi
    return y


@njit(cache=True, error_model="numpy")
def _update(x, mean, var, count, new_mean, new_var):
    n, k = x.shape
    bm = np.empty(k, np.float32)
    bv = np.empty(k, np.float32)
    _moments(x, bm, bv)
    tot = count + n
    for j in range(k):
        delta = np.float64(bm[j]) - mean[j]
        new_mean[j] = mean[j] + delta * n / tot
        m_b = bv[j] * np.float32(n)  # float32 · int: a float32 product, as numpy's
        m_2 = var[j] * count + np.float64(m_b) + delta * delta * count * n / tot
        new_var[j] = m_2 / tot


@njit(cache=True, error_model="numpy")
def _update_1d(x, mean, var, count):
    n = x.shape[0]
    bm, bv = _moments_1d(x)
    tot = count + n
    delta = bm - mean
    m_2 = var * count + bv * n + delta * delta * count * n / tot
    return mean + delta * n / tot, m_2 / tot


def update(x: Array, mean: Any, var: Any, count: float) -> tuple[Any, Any]:
    """(μ', σ²'): SB3's ``update_from_moments`` of (μ, σ², count) with the moments of a
    C-contiguous float32 batch ``x`` (n ≥ 1, k) and float64 (k,) μ, σ² (new float64 (k,)
    arrays), or of a float64 vector (n ≥ 1,) and float64 scalars (then two float64 scalars)."""
    if x.ndim == 1:
        m, v = _update_1d(x, float(mean), float(var), float(count))
        return np.float64(m), np.float64(v)
    new_mean = np.empty(x.shape[1])
    new_var = np.empty(x.shape[1])
    _update(x, mean, var, float(count), new_mean, new_var)
    return new_mean, new_var


@njit(cache=True, error_model="numpy")
def _normalize(obs, mean, den, clip, out):
    n, k = obs.shape
    for i in range(n):
        for j in range(k):
            y = (np.float64(obs[i, j]) - mean[j]) / den[j]
            out[i, j] = np.float32(_clip(y, -clip, clip))


def normalize(obs: Array, mean: Array, den: Array, clip: float) -> Array:
    """float32(clip((o − μ) / den, ±clip)) of a C-contiguous float32 batch (n, k) or one
    observation (k,) (as a batch of 1)."""
    out = np.empty(obs.shape, np.float32)
    if obs.ndim == 1:
        _normalize(obs.reshape(1, -1), mean, den, float(clip), out.reshape(1, -1))
    else:
        _normalize(obs, mean, den, float(clip), out)
    return out


@njit(cache=True, error_model="numpy")
def _update_normalize(x, mean, var, count, eps, clip, new_mean, new_var, out):
    _update(x, mean, var, count, new_mean, new_var)
    den = np.empty(x.shape[1])
    for j in range(x.shape[1]):
        den[j] = np.sqrt(new_var[j] + eps)
    _normalize(x, new_mean, den, clip, out)


@njit(cache=True, error_model="numpy")
def _update_returns(ret, r, gamma, mean, var, count, eps, clip, scale, dones, new_ret, out):
    n = r.shape[0]
    for i in range(n):
        new_ret[i] = ret[i] * gamma + r[i]
    new_mean, new_var = _update_1d(new_ret, mean, var, count)
    den = np.sqrt(new_var + eps)
    for i in range(n):
        out[i] = np.float32(_clip(r[i] / den, -clip, clip) if scale else r[i])
        if dones[i]:
            new_ret[i] = 0.0
    return new_mean, new_var


@njit(cache=True, error_model="numpy")
def _train_step(x, mean, var, count, new_mean, new_var, out_x, ret, r, r_mean, r_var, r_count,
                dones, new_ret, out_r, gamma, eps, clip_x, clip_r, scale):  # fmt: skip
    _update_normalize(x, mean, var, count, eps, clip_x, new_mean, new_var, out_x)
    return _update_returns(ret, r, gamma, r_mean, r_var, r_count, eps, clip_r, scale, dones,
                           new_ret, out_r)  # fmt: skip


def train_step(
    x: Array,
    stats: tuple[Array, Array, float],
    ret: Array,
    r: Array,
    ret_stats: tuple[Any, Any, float],
    dones: Array,
    gamma: float,
    eps: float,
    clip_x: float,
    clip_r: float,
    scale: bool,
) -> tuple[Array, Array, Array, Array, np.float64, np.float64, Array]:
    """One training step of SB3's ``VecNormalize``: (μ', σ²', õ, R', μ_R', σ²_R', r̃).

    ``x``: the observations, a C-contiguous float32 batch (n ≥ 1, k), with ``stats`` (μ, σ², c)
    float64 (k,) and their count: (μ', σ²') = :func:`update`, õ = float32(clip((x − μ') /
    √(σ²' + ε), ±clip_x)). ``r``: float64 (n,) rewards, ``ret`` R float64 (n,) with
    ``ret_stats`` R's float64 scalars and count: R' = γR + r, (μ_R', σ²_R') = :func:`update` of
    R', r̃ = float32(clip(r / √(σ²_R' + ε), ±clip_r)) (``scale``; else float32(r)), then R' ← 0
    where the bool (n,) ``dones``. The counts c' = n + c are the caller's (SB3's Python sum)."""
    n, k = x.shape
    new_mean, new_var, out_x = np.empty(k), np.empty(k), np.empty((n, k), np.float32)
    new_ret, out_r = np.empty(n), np.empty(n, np.float32)
    mean, var, count = stats
    r_mean, r_var, r_count = ret_stats
    m, v = _train_step(
        x, mean, var, float(count), new_mean, new_var, out_x,
        ret, r, float(r_mean), float(r_var), float(r_count), dones, new_ret, out_r,
        float(gamma), float(eps), float(clip_x), float(clip_r), bool(scale),
    )  # fmt: skip
    return new_mean, new_var, out_x, new_ret, np.float64(m), np.float64(v), out_r

"""The compiled passivity law (:mod:`baselines.passivity`): u^f_i of every agent of a batch
in one compiled call, slot by slot, each slot by its type's compiled force term
(:mod:`formation_envs.constraints.dispatch`), and the whole control u_i = u^v_i + u^f_i.

u^f_i's sum of its K masked slot terms adds left to right from 0.0. A slot's type is the
argmax of its one-hot field (an empty or failure-masked slot, all zeros, counts as type 0; its
mask of 0 zeroes the term).
"""

from __future__ import annotations

import numpy as np

from formation_envs.constraints import KINDS
from formation_envs.constraints.compiled import load
from formation_envs.constraints.dispatch import FORCE
from formation_envs.jit import njit
from formation_envs.kernels_numba import _max, _min

Array = np.ndarray


@njit(inline="always")
def _row_force(x, offsets, codes, damping, d):
    """u^f (a 3-tuple, entries past d are 0) of one observation row ``x`` (size,).

    ``offsets``: start of slot 0, slot size, K, then the field offsets within a slot (mask,
    kind, is_vertex, error, r1, w1, r2, w2) and the number of kind columns; ``codes``
    (n_kinds,) the kind code of each kind column; ``damping`` (n_codes,) D of each code."""
    start, size, n_slots = offsets[0], offsets[1], offsets[2]
    o_mask, o_kind, o_vert, o_err = offsets[3], offsets[4], offsets[5], offsets[6]
    o_r1, o_w1, o_r2, o_w2, n_kinds = offsets[7], offsets[8], offsets[9], offsets[10], offsets[11]
    acc0 = acc1 = acc2 = 0.0  # u^f, summed over the slots
    for k in range(n_slots):
        s = start + k * size
        # the slot's type: np.argmax of the one-hot (the first NaN, else the first maximum)
        kind = 0
        best = x[s + o_kind]
        if best == best:
            for c in range(1, n_kinds):
                v = x[s + o_kind + c]
                if v != v:
                    kind = c
                    break
                if v > best:
                    best, kind = v, c
        code = codes[kind]
        t = FORCE(
            code, load(x, s + o_err, d), load(x, s + o_r1, d), load(x, s + o_w1, d),
            load(x, s + o_r2, d), load(x, s + o_w2, d), x[s + o_vert] > 0.5, damping[code], d,
        )  # fmt: skip
        mask = x[s + o_mask]
        if k == 0:
            acc0, acc1, acc2 = 0.0 + t[0] * mask, 0.0 + t[1] * mask, 0.0 + t[2] * mask
        else:
            acc0, acc1, acc2 = acc0 + t[0] * mask, acc1 + t[1] * mask, acc2 + t[2] * mask
    return acc0, acc1, acc2


@njit
def _forces(obs, out, offsets, codes, damping):
    """u^f (M, d) of the M observation rows ``obs`` (M, size) into ``out``."""
    d = out.shape[1]
    for row in range(obs.shape[0]):
        f = _row_force(obs[row], offsets, codes, damping, d)
        for c in range(d):
            out[row, c] = f[c]


@njit
def _control(obs, out, offsets, codes, damping, o_vel, drv, d_t, scale, low, high, clip):
    """u_i = u^v_i + u^f_i (then · ``scale`` if > 0, clipped to [low_i, high_i] if ``clip``) of
    the M rows of ``obs`` (M, size), agent i = row mod N: u^v = (D^r_i v*) − D^t ξ_i with
    ``drv`` (N, d) the nominal (±)D^r_i v*."""
    n, d = drv.shape[0], drv.shape[1]
    for row in range(obs.shape[0]):
        x = obs[row]
        i = row % n
        f = _row_force(x, offsets, codes, damping, d)
        for c in range(d):
            u = (drv[i, c] - d_t * x[o_vel + c]) + f[c]
            if scale > 0.0:
                u = u * scale
            if clip:
                u = _min(_max(u, low[i, c]), high[i, c])  # np.clip: NaN stays NaN
            out[row, c] = u


def formation_force(obs: Array, d: int, offsets: Array, codes: Array, damping: Array) -> Array:
    """u^f ``(..., N, d)`` of observations ``(..., N, size)`` in float64 (tables:
    :func:`tables`)."""
    flat = np.ascontiguousarray(obs, dtype=float).reshape(-1, obs.shape[-1])
    out = np.empty((flat.shape[0], d))
    _forces(flat, out, offsets, codes, damping)
    return out.reshape(*obs.shape[:-1], d)


def control(
    obs: Array,
    tables: tuple[Array, Array, Array],
    o_vel: int,
    drv: Array,
    d_t: float,
    scale: float | None,
    bounds: tuple[Array, Array] | None,
) -> Array:
    """The controller's forces ``(..., N, d)`` of float64 observations ``(..., N, size)``
    (:meth:`baselines.passivity.PassivityController.batch`)."""
    flat = np.ascontiguousarray(obs).reshape(-1, obs.shape[-1])
    out = np.empty((flat.shape[0], drv.shape[1]))
    low, high = bounds if bounds is not None else (drv, drv)
    _control(
        flat, out, *tables, o_vel, drv, float(d_t), 0.0 if scale is None else float(scale),
        low, high, bounds is not None,
    )  # fmt: skip
    return out.reshape(*obs.shape[:-1], drv.shape[1])


def tables(layout, damping_of) -> tuple[Array, Array, Array]:
    """The kernel's (offsets, codes, damping) for an observation layout; ``damping_of(kind)``
    gives each type's D."""
    off = layout.slot_offsets
    offsets = np.array(
        [
            layout.slots.start,
            layout.slot_size,
            layout.max_degree,
            *(off[k].start for k in ("mask", "kind", "is_vertex", "error", "r1", "w1", "r2", "w2")),
            layout.n_kinds,
        ],
        dtype=np.int64,
    )
    codes = np.array([KINDS.index(k) for k in layout.kinds], dtype=np.int64)
    damping = np.zeros(len(KINDS))
    for k in layout.kinds:
        damping[KINDS.index(k)] = damping_of(k)
    return offsets, codes, damping

"""The compiled path of :func:`baselines.passivity.formation_force`: u^f_i of every agent of a
batch in one compiled call, slot by slot.

The numpy code of :mod:`baselines.passivity` stays the reference: this module repeats each
type's term operation by operation (no ``fastmath``, no FMA contraction), so the forces are the
same numbers bit for bit (``tests/test_passivity_numba.py``; a NaN may differ in its sign bit).
2-D only (every task; a 3-D formation takes the numpy path). Dot products, and u^f_i's sum of
its K masked slot terms, add left to right from 0.0, as numpy's reductions over fewer than 8
entries do (so −0 + −0 gives +0, as in numpy). A slot's type is the argmax of its one-hot
field (an empty or failure-masked slot, all zeros, counts as type 0; its mask of 0 zeroes the
term).

Importing this module loads (or, the first time, compiles) the kernel; :mod:`baselines.passivity`
does so on the first 2-D batch whose types all have their built-in term.
"""

from __future__ import annotations

import numpy as np

from formation_envs.jit import njit
from formation_envs.kernels_numba import (  # one home of the codes and the helpers
    ANGLE,
    BEARING,
    DISPLACEMENT,
    DISTANCE,
    KIND_CODES,
    _max,
    _min,
    floor_tiny,
)

Array = np.ndarray


@njit(inline="always")
def _row_force(x, offsets, codes, damping):
    """u^f (2 numbers) of one 2-D observation row ``x`` (size,).

    ``offsets``: start of slot 0, slot size, K, then the field offsets within a slot (mask,
    kind, is_vertex, error, r1, w1, r2, w2) and the number of kind columns; ``codes`` (n_kinds,)
    the kernel code of each kind column; ``damping`` (5,) D of each code."""
    start, size, n_slots = offsets[0], offsets[1], offsets[2]
    o_mask, o_kind, o_vert, o_err = offsets[3], offsets[4], offsets[5], offsets[6]
    o_r1, o_w1, o_r2, o_w2, n_kinds = offsets[7], offsets[8], offsets[9], offsets[10], offsets[11]
    acc0 = acc1 = 0.0  # u^f, summed over the slots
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
        damp = damping[code]
        e, r1, w1 = s + o_err, s + o_r1, s + o_w1
        if code == DISPLACEMENT:  # (r − r*) + D^f w
            t0 = x[e] + damp * x[w1]
            t1 = x[e + 1] + damp * x[w1 + 1]
        elif code == DISTANCE:  # r (e + D^d rᵀw)
            tau = x[e] + damp * (0.0 + x[r1] * x[w1] + x[r1 + 1] * x[w1 + 1])
            t0, t1 = x[r1] * tau, x[r1 + 1] * tau
        elif code == BEARING:  # P_r/|r| (e + D^b P_r w/|r|)
            n1 = floor_tiny(np.sqrt(0.0 + x[r1] * x[r1] + x[r1 + 1] * x[r1 + 1]))
            s0, s1 = x[r1] / n1, x[r1 + 1] / n1
            sw = 0.0 + s0 * x[w1] + s1 * x[w1 + 1]
            g0 = x[e] + (damp * (x[w1] - s0 * sw)) / n1
            g1 = x[e + 1] + (damp * (x[w1 + 1] - s1 * sw)) / n1
            sg = 0.0 + s0 * g0 + s1 * g1
            t0, t1 = (g0 - s0 * sg) / n1, (g1 - s1 * sg) / n1
        elif code == ANGLE:  # ∓g (e + d^a ė), 2-D
            r2, w2 = s + o_r2, s + o_w2
            a0, a1, b0, b1 = x[r1], x[r1 + 1], x[r2], x[r2 + 1]
            da0, da1, db0, db1 = x[w1], x[w1 + 1], x[w2], x[w2 + 1]
            vertex = x[s + o_vert] > 0.5
            if vertex:
                u0, u1, v0, v1 = a0, a1, b0, b1
                du0, du1, dv0, dv1 = da0, da1, db0, db1
            else:
                u0, u1, v0, v1 = -a0, -a1, b0 - a0, b1 - a1
                du0, du1, dv0, dv1 = -da0, -da1, db0 - da0, db1 - da1
            nu = floor_tiny(np.sqrt(0.0 + u0 * u0 + u1 * u1))
            nv = floor_tiny(np.sqrt(0.0 + v0 * v0 + v1 * v1))
            su0, su1, sv0, sv1 = u0 / nu, u1 / nu, v0 / nv, v1 / nv
            c_uv = 0.0 + su0 * sv0 + su1 * sv1
            gu0, gu1 = (sv0 - su0 * c_uv) / nu, (sv1 - su1 * c_uv) / nu
            c_vu = 0.0 + sv0 * su0 + sv1 * su1
            gv0, gv1 = (su0 - sv0 * c_vu) / nv, (su1 - sv1 * c_vu) / nv
            edot = (0.0 + gu0 * du0 + gu1 * du1) + (0.0 + gv0 * dv0 + gv1 * dv1)
            tau = x[e] + damp * edot
            if vertex:
                t0, t1 = (gu0 + gv0) * tau, (gu1 + gv1) * tau
            else:
                t0, t1 = -gu0 * tau, -gu1 * tau
        else:  # −½R(r1 − r2)(e + D^s ė), 2-D
            r2, w2 = s + o_r2, s + o_w2
            p0, p1 = x[r1 + 1], -x[r1]  # R r1
            q0, q1 = x[r2 + 1], -x[r2]  # R r2
            edot = 0.5 * ((0.0 + q0 * x[w1] + q1 * x[w1 + 1]) - (0.0 + p0 * x[w2] + p1 * x[w2 + 1]))
            tau = x[e] + damp * edot
            t0, t1 = (-0.5 * (p0 - q0)) * tau, (-0.5 * (p1 - q1)) * tau
        mask = x[s + o_mask]
        if k == 0:
            acc0, acc1 = 0.0 + t0 * mask, 0.0 + t1 * mask
        else:
            acc0, acc1 = acc0 + t0 * mask, acc1 + t1 * mask
    return acc0, acc1


@njit
def _forces(obs, out, offsets, codes, damping):
    """u^f (M, 2) of the M 2-D observation rows ``obs`` (M, size) into ``out``."""
    for row in range(obs.shape[0]):
        out[row, 0], out[row, 1] = _row_force(obs[row], offsets, codes, damping)


@njit
def _control(obs, out, offsets, codes, damping, o_vel, drv, d_t, scale, low, high, clip):
    """u_i = u^v_i + u^f_i (then · ``scale`` if > 0, clipped to [low_i, high_i] if ``clip``) of
    the M rows of ``obs`` (M, size), agent i = row mod N: u^v = (D^r_i v*) − D^t ξ_i with
    ``drv`` (N, 2) the nominal (±)D^r_i v*."""
    n = drv.shape[0]
    for row in range(obs.shape[0]):
        x = obs[row]
        i = row % n
        f0, f1 = _row_force(x, offsets, codes, damping)
        u0 = (drv[i, 0] - d_t * x[o_vel]) + f0
        u1 = (drv[i, 1] - d_t * x[o_vel + 1]) + f1
        if scale > 0.0:
            u0, u1 = u0 * scale, u1 * scale
        if clip:
            u0 = _min(_max(u0, low[i, 0]), high[i, 0])  # np.clip: NaN stays NaN
            u1 = _min(_max(u1, low[i, 1]), high[i, 1])
        out[row, 0], out[row, 1] = u0, u1


def formation_force(obs: Array, offsets: Array, codes: Array, damping: Array) -> Array:
    """u^f ``(..., N, 2)`` of 2-D float64 observations ``(..., N, size)`` (tables:
    :func:`tables`)."""
    flat = np.ascontiguousarray(obs).reshape(-1, obs.shape[-1])
    out = np.empty((flat.shape[0], 2))
    _forces(flat, out, offsets, codes, damping)
    return out.reshape(*obs.shape[:-1], 2)


def control(
    obs: Array,
    tables: tuple[Array, Array, Array],
    o_vel: int,
    drv: Array,
    d_t: float,
    scale: float | None,
    bounds: tuple[Array, Array] | None,
) -> Array:
    """The controller's forces ``(..., N, 2)`` of float64 observations ``(..., N, size)``
    (:meth:`baselines.passivity.PassivityController.batch`; float32 products would round
    differently from numpy's float64 ones)."""
    flat = np.ascontiguousarray(obs).reshape(-1, obs.shape[-1])
    out = np.empty((flat.shape[0], 2))
    low, high = bounds if bounds is not None else (drv, drv)
    _control(
        flat, out, *tables, o_vel, drv, float(d_t), 0.0 if scale is None else float(scale),
        low, high, bounds is not None,
    )  # fmt: skip
    return out.reshape(*obs.shape[:-1], 2)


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
    codes = np.array([KIND_CODES[k] for k in layout.kinds], dtype=np.int64)
    damping = np.zeros(len(KIND_CODES))
    for k in layout.kinds:
        damping[KIND_CODES[k]] = damping_of(k)
    return offsets, codes, damping

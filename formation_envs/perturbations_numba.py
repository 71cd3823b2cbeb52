"""The compiled runtime of the conditions (:mod:`formation_envs.perturbations`): the delayed,
noisy, failure-masked observations of B copies (:func:`observe`), the per-step condition infos
(:func:`step_infos`: failed agents, active constraints, failed agent, saturation and the
failure-aware infos of :func:`failure_infos`), the saturated, failure-zeroed forces
(:func:`actuate`) and the gust, disturbance and delay-buffer update (:func:`advance`), each in
one compiled call.

The numpy code of :mod:`formation_envs.perturbations` is the tests' reference (within round-off,
``tests/test_kernels_numba.py``); this module keeps its arithmetic order (no ``fastmath``). Per
incidence row (observing agent a, others o1, o2): r1 = (q_o1 − q_a) + σ n, w1 = (q̇_o1 − q̇_a) +
σ n′ (and r2, w2; a pair's noise is shared by every slot that measures it, "no member" adds 0),
the slot error of the row's type from the noisy r1, r2 by its compiled formula
(:mod:`formation_envs.constraints.dispatch`; docs/conditions.md), the slot zeroed (×
0) when one of the constraint's members has failed, the velocity error ξ_a = q̇_a − v* + σ n″
from the true velocity. Sums over agents and constraints add in numpy's pairwise order
(:mod:`formation_envs.kernels_numba`).
"""

from __future__ import annotations

import numpy as np

from formation_envs.constraints.compiled import load
from formation_envs.constraints.dispatch import ERROR
from formation_envs.jit import njit
from formation_envs.kernels_numba import (
    _max,
    _min,
    _pairwise,
    _sq,
    floor_tiny,
    pair_distance,
)

Array = np.ndarray


@njit
def observe(
    qm,
    vm,
    qdot,
    vstar,
    noise,
    std,
    noisy,
    rows,
    target,
    pair1,
    pair2,
    n_pairs,
    static,
    offs,
    active,
    masked,
    failed,
    removed,
    out,
):
    """Observations of every copy into ``out`` (B, N, size), any float dtype.

    ``rows`` (R, 7): observing agent, slot, type code, is_vertex, other1, other2, constraint;
    ``target`` (R, d); ``pair1``/``pair2`` (R,) the noise pair of (a, o1), (a, o2) (``n_pairs``:
    none); ``static`` (R, slot_size) the static slot fields; ``offs``: slots start, slot size,
    then the error, r1, w1, r2, w2 offsets within a slot, then the velocity-error start;
    ``active`` (B, C) and ``failed`` (B, N) used when ``masked`` (``removed``: zero a failed
    agent's whole row)."""
    bsz, n, d = qm.shape[0], qm.shape[1], qm.shape[2]
    size = out.shape[2]
    start, ssize = offs[0], offs[1]
    o_err, o_r1, o_w1, o_r2, o_w2, o_vel = offs[2], offs[3], offs[4], offs[5], offs[6], offs[7]
    n_rows = rows.shape[0]
    slot = np.empty(ssize)
    r1 = np.empty(3)
    w1 = np.empty(3)
    r2 = np.empty(3)
    w2 = np.empty(3)
    p_off = n_pairs * d  # the velocity noise of pair k starts at p_off + k·d
    own = 2 * n_pairs * d  # the agents' own velocity noise
    for b in range(bsz):
        for i in range(n):
            for c in range(size):
                out[b, i, c] = 0.0
        for r in range(n_rows):
            a, s_idx, code, vertex = rows[r, 0], rows[r, 1], rows[r, 2], rows[r, 3]
            o1, o2, con = rows[r, 4], rows[r, 5], rows[r, 6]
            for c in range(d):
                r1[c] = qm[b, o1, c] - qm[b, a, c]
                w1[c] = vm[b, o1, c] - vm[b, a, c]
                r2[c] = qm[b, o2, c] - qm[b, a, c]
                w2[c] = vm[b, o2, c] - vm[b, a, c]
            if noisy:
                k1, k2 = pair1[r], pair2[r]
                for c in range(d):
                    r1[c] = r1[c] + std * noise[b, k1 * d + c]
                    w1[c] = w1[c] + std * noise[b, p_off + k1 * d + c]
                    if k2 == n_pairs:  # no second member: the zero row of the numpy path
                        r2[c] = r2[c] + 0.0
                        w2[c] = w2[c] + 0.0
                    else:
                        r2[c] = r2[c] + std * noise[b, k2 * d + c]
                        w2[c] = w2[c] + std * noise[b, p_off + k2 * d + c]
            for c in range(ssize):
                slot[c] = static[r, c]
            # the slot error of the row's type from the (noisy) r1, r2
            e = ERROR(code, load(r1, 0, d), load(r2, 0, d), load(target[r], 0, d), vertex == 1, d)
            for c in range(d):
                slot[o_err + c] = e[c]
            for c in range(d):
                slot[o_r1 + c] = r1[c]
                slot[o_w1 + c] = w1[c]
                slot[o_r2 + c] = r2[c]
                slot[o_w2 + c] = w2[c]
            keep = not masked or active[b, con]
            base = start + s_idx * ssize
            for c in range(ssize):
                out[b, a, base + c] = slot[c] if keep else slot[c] * 0.0
        for i in range(n):
            for c in range(d):
                x = qdot[b, i, c] - vstar[b, c]
                if noisy:
                    x = x + std * noise[b, own + i * d + c]
                out[b, i, o_vel + c] = x
            if masked and removed and failed[b, i]:
                for c in range(size):
                    out[b, i, c] = 0.0


def plan(builder) -> tuple[Array, ...]:
    """(rows, target, static) of :func:`observe` for an ``ObservationBuilder``."""
    inc = builder.inc
    rows = np.stack(
        [inc.agent, inc.slot, inc.kind, inc.is_vertex, inc.other1, inc.other2, inc.constraint],
        axis=1,
    ).astype(np.int64)
    target = np.ascontiguousarray(inc.target, dtype=np.float64)
    return rows, target, np.ascontiguousarray(builder._static, dtype=np.float64)


def offsets(layout) -> Array:
    off = layout.slot_offsets
    names = ("error", "r1", "w1", "r2", "w2")
    return np.array(
        [
            layout.slots.start,
            layout.slot_size,
            *(off[k].start for k in names),
            layout.velocity_error.start,
        ],
        dtype=np.int64,
    )


@njit
def failure_infos(
    err,
    active,
    failed,
    any_failed,
    q,
    qdot,
    vstar,
    masses,
    energy_w,
    sensing,
    pair_member,
    all_pairs,
    removed,
    ham,
    ferr,
    verr,
    cdist,
    mdist,
):
    """The failure-aware info quantities of the copies with a failed agent, written over
    their entries of ``ham`` … ``mdist`` (B,) (``mdist`` only when ``removed``): H^cl, max |e|
    and the smallest constraint-partner distance over the active constraints, max |ξ_i| over
    the live agents, the smallest distance between live agents. ``sensing``/``all_pairs``
    (P, 2) agent pairs; ``pair_member`` (P, C) bool: constraint c uses sensing pair p."""
    bsz, n, d = q.shape[0], q.shape[1], q.shape[2]
    n_con = err.shape[1]
    terms = np.empty(max(n_con, n))
    xi2 = np.empty(n)
    for b in range(bsz):
        if not any_failed[b]:
            continue
        for i in range(n):
            x0 = qdot[b, i, 0] - vstar[b, 0]
            x1 = qdot[b, i, 1] - vstar[b, 1]
            x2 = qdot[b, i, 2] - vstar[b, 2] if d == 3 else 0.0
            xi2[i] = _sq(x0, x1, x2, d) * (0.0 if failed[b, i] else 1.0)
        for c in range(n_con):
            e = err[b, c]
            terms[c] = ((1.0 if active[b, c] else 0.0) * energy_w[c]) * (e * e)
        energy = _pairwise(terms, 0, n_con)
        for i in range(n):
            terms[i] = masses[b, i] * xi2[i]
        ham[b] = 0.5 * _pairwise(terms, 0, n) + energy
        worst = err[b, 0] if active[b, 0] else 0.0
        for c in range(1, n_con):
            worst = _max(worst, err[b, c] if active[b, c] else 0.0)
        ferr[b] = worst
        vmax = xi2[0]
        for i in range(1, n):
            vmax = _max(vmax, xi2[i])
        verr[b] = np.sqrt(vmax)
        best = np.inf
        for p in range(sensing.shape[0]):
            used = False
            for c in range(n_con):
                if active[b, c] and pair_member[p, c]:
                    used = True
                    break
            val = pair_distance(q, b, sensing[p, 0], sensing[p, 1], d) if used else np.inf
            best = val if p == 0 else _min(best, val)
        cdist[b] = best
        if removed:
            best = np.inf
            for p in range(all_pairs.shape[0]):
                i, j = all_pairs[p, 0], all_pairs[p, 1]
                live = not failed[b, i] and not failed[b, j]
                val = pair_distance(q, b, i, j, d) if live else np.inf
                best = val if p == 0 else _min(best, val)
            mdist[b] = best


@njit
def _actuate(force, limit, by_norm, fails, failed, applied, sat):
    bsz, n, d = force.shape
    for b in range(bsz):
        for i in range(n):
            f0, f1 = force[b, i, 0], force[b, i, 1]
            f2 = force[b, i, 2] if d == 3 else 0.0
            if by_norm:  # ũ = u · min(1, L / max(|u|, TINY)), saturated where |u| > L
                norm = np.sqrt(_sq(f0, f1, f2, d))
                scale = _min(1.0, limit / floor_tiny(norm))
                for c in range(d):
                    applied[b, i, c] = force[b, i, c] * scale
                hit = norm > limit
            else:  # ũ = clip(u, −L, L), saturated where some |u_c| ≥ L
                hit = False
                for c in range(d):
                    x = force[b, i, c]
                    applied[b, i, c] = _min(_max(x, -limit), limit)
                    hit = hit or abs(x) >= limit
            if fails and failed[b, i]:  # a failed actuator applies nothing (and is not saturated)
                for c in range(d):
                    applied[b, i, c] = 0.0
                hit = False
            sat[b, i] = hit


def actuate(
    force: Array, limit: float, by_norm: bool, fails: bool, failed: Array
) -> tuple[Array, Array]:
    """(ũ (B, N, d), saturated (B, N)) of :meth:`Perturbations.actuate
    <formation_envs.perturbations.Perturbations.actuate>` with a force limit L: the norm
    (``by_norm``) or box saturation, then the failed agents' (``failed`` (B, N) when ``fails``)
    forces zeroed."""
    applied = np.empty(force.shape)
    sat = np.empty(force.shape[:2], dtype=np.bool_)
    _actuate(
        np.ascontiguousarray(force, dtype=np.float64),
        float(limit),
        by_norm,
        fails,
        failed,
        applied,
        sat,
    )
    return applied, sat


@njit
def step_infos(
    steps,
    fail_agent,
    fail_step,
    member,
    sat,
    err,
    q,
    qdot,
    vstar,
    masses,
    energy_w,
    sensing,
    pair_member,
    all_pairs,
    removed,
    ham0,
    ferr0,
    verr0,
    mdist0,
    cdist0,
    failed,
    active,
    any_failed,
    out,
):
    """The conditions' per-step infos of :meth:`Perturbations.update_infos
    <formation_envs.perturbations.Perturbations.update_infos>` in one call; returns whether
    some copy has a failed agent.

    ``failed`` (B, N): agent i = ``fail_agent[b]`` from step ``fail_step[b]`` on (k ≥ k_f),
    ``any_failed`` (B,), ``active`` (B, C): no member (``member`` (C, N) bool) has failed;
    ``out`` (7, B): the failure-aware H^cl, max |e|, max |ξ_i|, min distance (changed only
    when ``removed``), min constraint distance (:func:`failure_infos`; the fused pass's
    ``ham0`` … ``cdist0`` where no agent has failed), then the failed agent (−1 before the
    failure) and the fraction of saturated agents Σ_i sat_i / N (``sat`` (B, N) bool)."""
    bsz, n = failed.shape
    n_con = member.shape[0]
    some = False
    for b in range(bsz):
        k_f, agent = fail_step[b], fail_agent[b]
        hit = False
        for i in range(n):
            f = i == agent and steps[b] >= k_f
            failed[b, i] = f
            hit = hit or f
        any_failed[b] = hit
        some = some or hit
        for c in range(n_con):
            ok = True
            if hit:
                for i in range(n):
                    if member[c, i] and failed[b, i]:
                        ok = False
            active[b, c] = ok
        out[0, b], out[1, b], out[2, b] = ham0[b], ferr0[b], verr0[b]
        out[3, b], out[4, b] = mdist0[b], cdist0[b]
        out[5, b] = float(agent) if hit else -1.0
        count = 0
        for i in range(n):
            if sat[b, i]:
                count += 1
        out[6, b] = float(count) / n
    if some:
        failure_infos(
            err, active, failed, any_failed, q, qdot, vstar, masses, energy_w, sensing,
            pair_member, all_pairs, removed, out[0], out[1], out[2], out[4], out[3],
        )  # fmt: skip
    return some


@njit
def advance(
    gust, draws, a, b_ou, wind, gust_out, disturbance, q, qdot, q_hist, v_hist, head, delayed
):
    """After a plant step: the OU gusts g⁺ = a g + b n (n: the first N·d entries of each
    copy's ``draws`` row) into ``gust_out`` (unless it is empty: no gusts), the disturbance
    w + g⁺ into ``disturbance`` (unless empty), and with ``delayed`` q, q̇ into entry ``head``
    of the delay buffers ``q_hist``, ``v_hist`` (k + 1, B, N, d)."""
    bsz, n, d = q.shape
    gusty = gust_out.shape[0] > 0
    disturbed = disturbance.shape[0] > 0
    for b in range(bsz):
        for i in range(n):
            for c in range(d):
                g = gust[b, i, c]
                if gusty:
                    g = a * g + b_ou * draws[b, i * d + c]
                    gust_out[b, i, c] = g
                if disturbed:
                    disturbance[b, i, c] = wind[c] + g
                if delayed:
                    q_hist[head, b, i, c] = q[b, i, c]
                    v_hist[head, b, i, c] = qdot[b, i, c]

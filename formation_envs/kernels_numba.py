"""The compiled fused pass of :mod:`formation_envs.core`, the one engine of the step: every info
quantity of :data:`~formation_envs.core.MEASURED_KEYS` and the observations of B copies in one
compiled call, copy by copy (``prange`` over the copies from :data:`PARALLEL_MIN_COPIES` on, on
``threads`` threads).

The numpy formation and observation code is the tests' reference (``tests/oracle.py``, within
round-off). H^cl = ½ Σ_i m_i |ξ_i|² + Σ_g w_g Σ |e|² (docs/theory.md §3), each constraint's e
by its type's compiled formula (:mod:`formation_envs.constraints.dispatch`) from the legs
r1 = q_o1 − q_a, r2 = q_o2 − q_a of its first member a; sums over agents and constraints in
numpy's pairwise order (:func:`_pairwise`), no ``fastmath``.

Importing this module loads (or, the first time, compiles) the kernels; compiled code is
cached on disk (:mod:`formation_envs.jit`), so only the first process pays the compile time.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np
from numba import prange

from formation_envs.constraints import KINDS, TINY, EdgeGroup
from formation_envs.constraints.dispatch import ERROR
from formation_envs.formation import Formation
from formation_envs.jit import njit
from formation_envs.observation import ObservationBuilder

Array = np.ndarray

#: From this many copies on the kernel runs over the copies on ``threads`` threads (below, the
#: serial kernel: a parallel launch costs more than it saves). On the idle 2-core machine two
#: threads were 0.89x one thread at 32 copies and 1.08-1.47x from 1024 to 8192 (docs/benchmark.md,
#: "Threads"); on a machine whose other cores are busy they are slower: pass ``threads=1``.
PARALLEL_MIN_COPIES = 1024
#: The parallel kernel splits the copies into this many slices per thread (scheduled as the
#: threading layer does; more slices even out a thread that starts late).
CHUNKS_PER_THREAD = 4
#: Up to this many agents the smallest distance checks every pair (and the pass names the
#: closest pair); above, a sweep along x.
ALL_PAIRS_MAX = 32
#: The closest-pair indices of a formation larger than ALL_PAIRS_MAX (not computed here).
NOT_PAIRED = -2
#: The rows of the pass's infos: ``core.MEASURED_KEYS``.
MEASURED = 7

# meta[...] indices of the plan's integer settings
_D, _K, _SIZE, _SLOT, _OFF_ERR, _OFF_R1, _OFF_R2, _HAS_O2, _SCALAR, _NPAIRS = range(10)


@dataclass(frozen=True, eq=False)
class Plan:
    """The tables of one formation the kernels read (built once per simulator).

    ``cons`` (M, 4): kind code and members of every constraint (``kernel_table``: the first
    member, then the ends of r1 and r2), groups in formation order; ``ctarget`` (M, 3): the
    first member's slot target; ``groups`` (G, 4): kind code, first constraint, count, whether
    the error is a vector; ``gweight`` (G,): w_g;
    ``pairs`` (P, 2): sensing pairs; ``rows`` (R, 5): the observation's stacked error rows
    (source: 0 a constraint's error, 1 an incidence's own slot error; then the constraint or
    kind code, agent, other1, other2), ``rvertex`` (R,) and ``rtarget`` (R, 3) their is_vertex
    and slot target (incidence rows); ``slots`` (N·K, 3): other1, other2, error row of every
    slot and ``sign`` (N·K,) its error sign. Observation entry k of agent row (N·size) is
    ``src[plus[k]] − src[minus[k]]``, ``src`` = [0 | the static observation (``src0``) | q | q̇
    | ξ | the signed error field of every slot (N·K·d)], x − 0 = x exactly. ``corder`` (M,):
    the position in ``formation.constraints`` of every constraint of ``cons`` (where its |e|
    goes in the (B, C) constraint errors).
    """

    meta: Array
    cons: Array
    ctarget: Array
    groups: Array
    gweight: Array
    pairs: Array
    rows: Array
    rvertex: Array
    rtarget: Array
    slots: Array
    sign: Array
    src0: Array
    dyn: Array
    plus: Array
    minus: Array
    corder: Array

    @property
    def size(self) -> int:
        """Entries of one agent's observation."""
        return int(self.meta[_SIZE])

    @cached_property
    def tables(self) -> tuple[Array, ...]:
        """The kernels' plan arguments, in their order."""
        return (
            self.meta, self.cons, self.ctarget, self.groups, self.gweight, self.pairs,
            self.rows, self.rvertex, self.rtarget, self.slots, self.sign, self.src0,
            self.dyn, self.plus, self.minus, self.corder,
        )  # fmt: skip

    @cached_property
    def no_obs(self) -> tuple[Array, Array]:
        """Empty observation and finiteness arrays for a pass without observations."""
        return np.empty((0, 0, self.size), np.float32), np.empty(0, np.bool_)

    @classmethod
    def build(cls, formation: Formation, builder: ObservationBuilder) -> Plan:
        d = formation.dim
        cons, ctarget, groups, gweight = [], [], [], []
        start = {}
        for kind, g in formation.groups.items():
            code = KINDS.index(kind)
            start[kind] = len(cons)
            groups.append((code, len(cons), g.size, g.spec_type.vector_error))
            gweight.append(g.spec_type.energy_weight)
            members, target = g.kernel_table()
            cons.extend((code, *row) for row in members.tolist())
            ctarget.extend(target)
        plan = builder._plan
        rows, rvertex, rtarget = [], [], []
        for kind, inc, _ in plan.blocks:
            g = formation.groups[kind]
            if isinstance(g, EdgeGroup):
                for m in range(g.size):
                    rows.append((0, start[kind] + m, 0, 0, 0))
                    rvertex.append(False)
                    rtarget.append(np.zeros(3))
            else:
                for r in range(len(inc.agent)):
                    a, o1, o2 = int(inc.agent[r]), int(inc.other1[r]), int(inc.other2[r])
                    rows.append((1, KINDS.index(kind), a, o1, o2))
                    rvertex.append(bool(inc.is_vertex[r]))
                    t = np.zeros(3)
                    t[:d] = inc.target[r]
                    rtarget.append(t)
        lay = builder.layout
        off = lay.slot_offsets
        # the kernel writes a slot as [static fields | error | r1 | w1 | r2 | w2], each d wide
        assert off["error"].start == off["target"].stop and off["r1"].start == off["error"].stop
        assert off["r2"].start == off["r1"].start + 2 * d and lay.slot_size == off["r2"].stop + d
        other2 = plan.agent if plan.other2 is None else plan.other2
        sign = np.ones(len(plan.agent)) if plan.err_sign is None else plan.err_sign[:, 0]
        pairs = formation.sensing_pairs
        src0, dyn, plus, minus = _gather_tables(formation, builder)
        meta = np.array(
            [
                d,
                lay.max_degree,
                lay.size,
                lay.slot_size,
                off["error"].start,
                off["r1"].start,
                off["r2"].start,
                plan.other2 is not None,
                bool(plan.scalar_error),
                len(pairs),
            ],
            dtype=np.int64,
        )
        return cls(
            meta=meta,
            cons=np.array(cons, dtype=np.int64).reshape(-1, 4),
            ctarget=np.array(ctarget, dtype=float).reshape(-1, 3),
            groups=np.array(groups, dtype=np.int64).reshape(-1, 4),
            gweight=np.array(gweight, dtype=float),
            pairs=np.ascontiguousarray(pairs, dtype=np.int64).reshape(-1, 2),
            rows=np.array(rows, dtype=np.int64).reshape(-1, 5),
            rvertex=np.array(rvertex, dtype=np.bool_),
            rtarget=np.array(rtarget, dtype=float).reshape(-1, 3),
            slots=np.stack([plan.other1, other2, plan.err_index], axis=1).astype(np.int64),
            sign=np.ascontiguousarray(sign, dtype=float),
            src0=src0,
            dyn=dyn,
            plus=plus,
            minus=minus,
            corder=np.concatenate([formation._order[k] for k in formation.groups]).astype(np.int64),
        )


def _gather_tables(
    formation: Formation, builder: ObservationBuilder
) -> tuple[Array, Array, Array, Array]:
    """``src0``, the measured entries ``dyn`` of the flattened agent rows (N·size) and their
    ``plus``/``minus`` indices into the source vector (see :class:`Plan`): the same fields as
    the numpy builder writes (``ObservationBuilder.build_from_errors``), each one as a
    difference; every other entry is the template's."""
    lay, plan = builder.layout, builder._plan
    n, d, k_deg, size = formation.n_agents, formation.dim, lay.max_degree, lay.size
    off = lay.slot_offsets
    template = plan.templates[np.dtype(np.float64)]
    src0 = np.zeros(1 + n * size + 3 * n * d + n * k_deg * d)
    src0[1 : 1 + n * size] = template.reshape(-1)
    q0 = 1 + n * size
    v0, x0, e0 = q0 + n * d, q0 + 2 * n * d, q0 + 3 * n * d
    plus = (1 + np.arange(n * size)).reshape(n, size)  # default: the template's entry
    minus = np.zeros((n, size), dtype=np.int64)
    for i in range(n):
        plus[i, :d] = x0 + i * d + np.arange(d)  # ξ_i
        for s in range(k_deg):
            p, base = i * k_deg + s, d + s * lay.slot_size
            err = base + off["error"].start
            width = 1 if plan.scalar_error else d  # scalar errors: (e, template 0 …)
            plus[i, err : err + width] = e0 + p * d + np.arange(width)
            others = [("r1", plan.other1)] + (
                [("r2", plan.other2)] if plan.other2 is not None else []
            )
            for name, other in others:
                o = int(other[p])
                for first, start in ((off[name].start, q0), (off[name].start + d, v0)):
                    cols = base + first + np.arange(d)
                    plus[i, cols] = start + o * d + np.arange(d)
                    minus[i, cols] = start + i * d + np.arange(d)
    plus, minus = plus.reshape(-1).astype(np.int64), minus.reshape(-1)
    # only the measured entries are gathered; the others are copied from the template
    dyn = np.flatnonzero((plus != 1 + np.arange(n * size)) | (minus != 0)).astype(np.int64)
    if not np.all(np.isfinite(template)):  # the kernel checks only the measured entries
        raise ValueError("the observation template must be finite")
    return src0, dyn, plus[dyn], minus[dyn]


# ------------------------------------------------------------------------------ kernels
@njit
def zoh_step(q, qdot, force, decay, phi1, phi2, mass, unit_mass, q_out, qdot_out) -> bool:
    """The exact ZOH step of :func:`~formation_envs.dynamics.zoh_apply`, the same arithmetic:
    a = u/m (a = u when ``unit_mass``), q⁺ = (φ₁ q̇ + q) + φ₂ a, q̇⁺ = φ₁ a + e^{−a dt} q̇,
    coefficients (B, N); returns whether every entry of q⁺ and q̇⁺ is finite."""
    bad = False
    for b in range(q.shape[0]):
        for i in range(q.shape[1]):
            p1, p2, dc, m = phi1[b, i], phi2[b, i], decay[b, i], mass[b, i]
            for c in range(q.shape[2]):
                a = force[b, i, c] if unit_mass else force[b, i, c] / m
                v = qdot[b, i, c]
                x = (p1 * v + q[b, i, c]) + p2 * a
                w = p1 * a + dc * v
                q_out[b, i, c] = x
                qdot_out[b, i, c] = w
                bad |= (x - x != 0.0) | (w - w != 0.0)
    return not bad


@njit(inline="always")
def _block(a: Array, lo: int, n: int) -> float:
    """Σ a[lo:lo+n] for n ≤ 128 in numpy's order: left to right below 8 numbers, else 8
    accumulators, combined pairwise, then the rest left to right."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    stop = n - n % 8
    while i < stop:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@njit(inline="always")
def _pairwise(a: Array, lo: int, n: int) -> float:
    """Σ a[lo:lo+n] in numpy's order (``np.add.reduce``'s pairwise summation): blocks of up to
    128 numbers (:func:`_block`), above that the sum of the two halves (the first a multiple
    of 8 long). numpy recurses; this walks the same tree with an explicit stack (a recursive
    function breaks numba's on-disk cache)."""
    if n <= 128:
        return _block(a, lo, n)
    los = np.empty(64, np.int64)
    ns = np.empty(64, np.int64)
    phase = np.zeros(64, np.int64)  # 0: not split yet; 1: left half running; 2: right half
    left = np.empty(64)
    top = 0
    los[0], ns[0] = lo, n
    while True:
        m = ns[top]
        if phase[top] == 0 and m > 128:  # split: run the left half first
            phase[top] = 1
            h = m // 2
            h -= h % 8
            los[top + 1], ns[top + 1], phase[top + 1] = los[top], h, 0
            top += 1
            continue
        val = _block(a, los[top], m)
        top -= 1
        while top >= 0:  # hand the value up until some frame still has a right half to run
            if phase[top] == 1:
                left[top] = val
                phase[top] = 2
                h = ns[top] // 2
                h -= h % 8
                los[top + 1], ns[top + 1], phase[top + 1] = los[top] + h, ns[top] - h, 0
                top += 1
                break
            val = left[top] + val
            top -= 1
        if top < 0:
            return val


@njit
def _sq(x0: float, x1: float, x2: float, d: int) -> float:
    """|x|² as numpy's ``einsum('…i,…i')`` sums it (3-D: its two lanes, (x₀² + x₂²) + x₁²)."""
    if d == 2:
        return x0 * x0 + x1 * x1
    return (x0 * x0 + x2 * x2) + x1 * x1


@njit(inline="always")
def floor_tiny(x: float) -> float:
    """``np.maximum(x, TINY)``: NaN stays NaN."""
    if x != x or x >= TINY:
        return x
    return TINY


@njit(inline="always")
def pair_distance(q, b: int, i: int, j: int, d: int) -> float:
    """|q_j − q_i| of copy b, as ``np.sqrt(einsum)`` of the difference gives it."""
    return np.sqrt(
        _sq(
            q[b, j, 0] - q[b, i, 0],
            q[b, j, 1] - q[b, i, 1],
            q[b, j, 2] - q[b, i, 2] if d == 3 else 0.0,
            d,
        )
    )


@njit(inline="always")
def _leg(q, b: int, i: int, j: int, d: int):
    """q_j − q_i of copy b as a 3-tuple."""
    return (
        q[b, j, 0] - q[b, i, 0],
        q[b, j, 1] - q[b, i, 1],
        q[b, j, 2] - q[b, i, 2] if d == 3 else 0.0,
    )


@njit
def _max(a: float, b: float) -> float:
    """``np.maximum``: NaN if either is NaN."""
    if a != a or b != b:
        return np.nan
    return a if a >= b else b


@njit
def _min(a: float, b: float) -> float:
    """``np.minimum``: NaN if either is NaN."""
    if a != a or b != b:
        return np.nan
    return a if a <= b else b


@njit
def _copies(
    lo,
    hi,
    q,
    qdot,
    masses,
    vstar,
    meta,
    cons,
    ctarget,
    groups,
    gweight,
    pairs,
    rows,
    rvertex,
    rtarget,
    slots,
    sign,
    src0,
    dyn,
    plus,
    minus,
    corder,
    obs,
    infos,
    cerr,
    finite,
    want_obs,
):
    """Copies lo … hi − 1: infos[:, b] (H^cl, max |e|, max |ξ_i|, min distance, min
    constraint distance, the closest pair's i < j), cerr[b] (|e| per constraint, formation
    order: ``corder``) and, with ``want_obs``, obs[b] and finite[b]. One function body, no
    per-copy call or view: numba counts references to every array a call or a view takes,
    atomically, which costs more than a copy's arithmetic."""
    n, m_all, d = q.shape[1], cons.shape[0], meta[_D]
    k_deg = meta[_K]
    n_rows = rows.shape[0]
    xi = np.zeros((n, 3))  # scratch; err and rv stay zero where no copy writes
    kin = np.empty(n)
    err = np.zeros((m_all, 3))
    sq = np.empty(m_all * 3)
    rv = np.zeros((n_rows + 1, 3))
    src = src0.copy()  # [0 | template | q | q̇ | ξ | error fields], see Plan.build
    row = n * meta[_SIZE]
    at_q = 1 + row
    at_v, at_x, at_e = at_q + n * d, at_q + 2 * n * d, at_q + 3 * n * d
    flat = obs.reshape(obs.shape[0], row)
    for b in range(lo, hi):
        # ξ_i = q̇_i − v*, |ξ_i|², ½ Σ_i m_i |ξ_i|²
        vmax = -np.inf
        for i in range(n):
            x0 = qdot[b, i, 0] - vstar[b, 0]
            x1 = qdot[b, i, 1] - vstar[b, 1]
            x2 = qdot[b, i, 2] - vstar[b, 2] if d == 3 else 0.0
            xi[i, 0], xi[i, 1], xi[i, 2] = x0, x1, x2
            s = _sq(x0, x1, x2, d)
            kin[i] = masses[b, i] * s
            vmax = s if i == 0 else _max(vmax, s)
        # errors e of every constraint (scalar ones in column 0) and the squares of the energy
        energy = 0.0
        worst = -np.inf
        first = True
        for g in range(groups.shape[0]):
            code, first_m, cnt = groups[g, 0], groups[g, 1], groups[g, 2]
            vector = groups[g, 3] == 1
            for m in range(first_m, first_m + cnt):
                a, h, c = cons[m, 1], cons[m, 2], cons[m, 3]
                r1 = _leg(q, b, a, h, d)
                r2 = r1 if c == h else _leg(q, b, a, c, d)  # an edge repeats its head
                e = ERROR(code, r1, r2, (ctarget[m, 0], ctarget[m, 1], ctarget[m, 2]), True, d)
                err[m, 0], err[m, 1], err[m, 2] = e
                if vector:
                    mag = np.sqrt(_sq(err[m, 0], err[m, 1], err[m, 2], d))
                else:
                    mag = abs(err[m, 0])
                cerr[b, corder[m]] = mag
                worst = mag if first else _max(worst, mag)
                first = False
            # energy w_g Σ |e|² over the group's (M_g[, d]) errors, flattened row-major
            k = 0
            width = d if vector else 1
            for m in range(first_m, first_m + cnt):
                for j in range(width):
                    sq[k] = err[m, j] * err[m, j]
                    k += 1
            part = gweight[g] * _pairwise(sq, 0, k)
            energy = part if g == 0 else energy + part
        infos[0, b] = 0.5 * _pairwise(kin, 0, n) + energy
        infos[1, b] = worst
        infos[2, b] = np.sqrt(vmax)
        # smallest squared distance between constraint partners, then between any two agents
        best_c = np.inf
        for p in range(meta[_NPAIRS]):
            i, j = pairs[p, 0], pairs[p, 1]
            s = _sq(
                q[b, j, 0] - q[b, i, 0],
                q[b, j, 1] - q[b, i, 1],
                q[b, j, 2] - q[b, i, 2] if d == 3 else 0.0,
                d,
            )
            best_c = s if p == 0 else _min(best_c, s)
        best = best_c
        near, ci, cj = np.inf, -1, -1  # the closest pair: the first in row-major order, no NaN
        if n <= ALL_PAIRS_MAX:
            for i in range(n):
                for j in range(i + 1, n):
                    s = _sq(
                        q[b, j, 0] - q[b, i, 0],
                        q[b, j, 1] - q[b, i, 1],
                        q[b, j, 2] - q[b, i, 2] if d == 3 else 0.0,
                        d,
                    )
                    best = _min(best, s)
                    if s < near:
                        near, ci, cj = s, i, j
        else:
            # sweep along x: a pair whose x-gap² reaches the best so far cannot beat it; the
            # closest pair's indices are left to proximity.closest_pairs
            ci = cj = NOT_PAIRED
            order = np.argsort(q[b, :, 0])
            for ii in range(n):
                i = order[ii]
                for jj in range(ii + 1, n):
                    j = order[jj]
                    gap = q[b, j, 0] - q[b, i, 0]
                    if not gap * gap < best:
                        break
                    s = _sq(
                        gap, q[b, j, 1] - q[b, i, 1], q[b, j, 2] - q[b, i, 2] if d == 3 else 0.0, d
                    )
                    best = _min(best, s)
        infos[3, b] = np.sqrt(best)
        infos[4, b] = np.sqrt(best_c)
        infos[5, b], infos[6, b] = ci, cj
        if not want_obs:
            continue
        # the observation's stacked error rows (R + 1, d): edge errors, incidence slot errors, 0
        for r in range(n_rows):
            if rows[r, 0] == 0:
                m = rows[r, 1]
                rv[r, 0], rv[r, 1], rv[r, 2] = err[m, 0], err[m, 1], err[m, 2]
                continue
            a, o1, o2 = rows[r, 2], rows[r, 3], rows[r, 4]
            e = ERROR(
                rows[r, 1], _leg(q, b, a, o1, d), _leg(q, b, a, o2, d),
                (rtarget[r, 0], rtarget[r, 1], rtarget[r, 2]), rvertex[r], d,
            )  # fmt: skip
            rv[r, 0], rv[r, 1], rv[r, 2] = e
        # the source vector of this copy: q, q̇, ξ and every slot's signed error field, beside
        # the template (filled once); then every observation entry is src[plus] − src[minus]
        for i in range(n):
            for c in range(d):
                src[at_q + i * d + c] = q[b, i, c]
                src[at_v + i * d + c] = qdot[b, i, c]
                src[at_x + i * d + c] = xi[i, c]
        for p in range(n * k_deg):
            r = slots[p, 2]
            for c in range(d):
                src[at_e + p * d + c] = rv[r, c] * sign[p]
        # one tight loop over the row; bad: some entry is NaN or ±inf (x − x ≠ 0; an OR, not a
        # sum, which would chain every entry on the adder's latency)
        bad = False
        for k in range(row):  # the template (static fields, zeros), a contiguous copy
            flat[b, k] = src0[1 + k]
        for j in range(dyn.shape[0]):
            v = obs.dtype.type(src[plus[j]] - src[minus[j]])
            flat[b, dyn[j]] = v
            bad |= v - v != 0.0
        finite[b] = not bad


@njit
def _measure_serial(
    q,
    qdot,
    masses,
    vstar,
    meta,
    cons,
    ctarget,
    groups,
    gweight,
    pairs,
    rows,
    rvertex,
    rtarget,
    slots,
    sign,
    src0,
    dyn,
    plus,
    minus,
    corder,
    obs,
    infos,
    cerr,
    finite,
    want_obs,
):
    _copies(
        0,
        q.shape[0],
        q,
        qdot,
        masses,
        vstar,
        meta,
        cons,
        ctarget,
        groups,
        gweight,
        pairs,
        rows,
        rvertex,
        rtarget,
        slots,
        sign,
        src0,
        dyn,
        plus,
        minus,
        corder,
        obs,
        infos,
        cerr,
        finite,
        want_obs,
    )


@njit(parallel=True)
def _measure_parallel(
    chunks,
    q,
    qdot,
    masses,
    vstar,
    meta,
    cons,
    ctarget,
    groups,
    gweight,
    pairs,
    rows,
    rvertex,
    rtarget,
    slots,
    sign,
    src0,
    dyn,
    plus,
    minus,
    corder,
    obs,
    infos,
    cerr,
    finite,
    want_obs,
):
    """:func:`_measure_serial` over ``chunks`` contiguous slices of the copies in parallel."""
    bsz = q.shape[0]
    for c in prange(chunks):
        _copies(
            c * bsz // chunks,
            (c + 1) * bsz // chunks,
            q,
            qdot,
            masses,
            vstar,
            meta,
            cons,
            ctarget,
            groups,
            gweight,
            pairs,
            rows,
            rvertex,
            rtarget,
            slots,
            sign,
            src0,
            dyn,
            plus,
            minus,
            corder,
            obs,
            infos,
            cerr,
            finite,
            want_obs,
        )


def measure(
    plan: Plan,
    q: Array,
    qdot: Array,
    masses: Array,
    target_velocity: Array,
    obs_dtype: np.dtype | type | None,
    threads: int,
) -> tuple[Array, Array, Array | None, Array | None]:
    """The fused pass of B copies (C-contiguous float64 arrays): ``infos`` (MEASURED, B) in
    :data:`~formation_envs.core.MEASURED_KEYS` order, |e| per constraint (B, C) in
    ``formation.constraints`` order (``Formation.constraint_errors``' numbers) and, unless
    ``obs_dtype`` is None, the observations (B, N, size) and per-copy finiteness (B,)."""
    bsz, n = q.shape[0], q.shape[1]
    infos = np.empty((MEASURED, bsz))
    cerr = np.empty((bsz, plan.corder.shape[0]))
    if obs_dtype is None:
        obs, finite = plan.no_obs
    else:
        obs = np.empty((bsz, n, plan.size), obs_dtype)
        finite = np.empty(bsz, np.bool_)
    args = (q, qdot, masses, target_velocity, *plan.tables, obs, infos, cerr, finite)
    if bsz >= PARALLEL_MIN_COPIES and threads > 1:
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        _measure_parallel(threads * CHUNKS_PER_THREAD, *args, obs_dtype is not None)
    else:
        _measure_serial(*args, obs_dtype is not None)
    if obs_dtype is None:
        return infos, cerr, None, None
    return infos, cerr, obs, finite

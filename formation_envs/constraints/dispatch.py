"""The registered types' compiled formulas behind their kind codes (the registry position):
``ERROR(code, r1, r2, target, vertex, d)`` and ``FORCE(code, e, r1, w1, r2, w2, vertex, D, d)``
(:mod:`formation_envs.constraints.compiled` states the convention), and their batched form for
numpy callers. Built once from :data:`~formation_envs.constraints.REGISTRY` at import.
"""

from __future__ import annotations

import numpy as np

from formation_envs.constraints import REGISTRY
from formation_envs.constraints.compiled import dispatch_error, dispatch_force, load
from formation_envs.jit import njit

Array = np.ndarray

#: e of the type with code ``code`` (first argument) from a member's relative measurements.
ERROR = dispatch_error([spec.error_kernel for spec in REGISTRY.values()])
#: The passivity law's force of the type with code ``code`` from one observation slot.
FORCE = dispatch_force([spec.force_kernel for spec in REGISTRY.values()])


@njit
def _slot_errors(codes, vertex, target, r1, r2, out):
    """out[b, r] = ERROR(codes[r], r1[b, r], r2[b, r], target[b, r], vertex[r], d)."""
    d = out.shape[2]
    for b in range(out.shape[0]):
        for r in range(out.shape[1]):
            e = ERROR(
                codes[r], load(r1[b, r], 0, d), load(r2[b, r], 0, d),
                load(target[b, r], 0, d), vertex[r], d,
            )  # fmt: skip
            for c in range(d):
                out[b, r, c] = e[c]


def slot_errors(codes: Array, vertex: Array, target: Array, r1: Array, r2: Array) -> Array:
    """The error fields (…, R, d) of R rows from relative measurements r1, r2 (…, R, d), slot
    targets (…, R, d) and each row's kind code and is_vertex (R,); a scalar error is (e, 0, …)."""
    r1 = np.asarray(r1, dtype=float)
    shape = r1.shape
    r, d = shape[-2], shape[-1]
    flat = (int(np.prod(shape[:-2], dtype=np.int64)), r, d)
    out = np.empty(flat)
    _slot_errors(
        np.ascontiguousarray(codes, dtype=np.int64),
        np.ascontiguousarray(vertex, dtype=np.bool_),
        np.ascontiguousarray(np.broadcast_to(target, shape), dtype=float).reshape(flat),
        np.ascontiguousarray(r1).reshape(flat),
        np.ascontiguousarray(np.broadcast_to(r2, shape), dtype=float).reshape(flat),
        out,
    )
    return out.reshape(shape)

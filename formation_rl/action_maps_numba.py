"""The optional numba fast path of the residual action map for a batch of unit actions
(``pip install 'formation-envs[fast]'``): :func:`~formation_rl.action_maps.compose_force`'s
residual force u = clip(u^base + σ_res · a, ±ū) in one compiled pass, numpy's numbers bit for
bit.

* :func:`residual_force`: for each entry, a as float64 (exact), checked as
  :func:`~formation_rl.action_maps.check_unit_action` checks it (finite, |a| ≤ 1 + 10⁻⁶);
  then u = u^base + σ_res · a in float64 (a product, then a sum: no fused multiply-add), clipped
  as numpy's loop for constant bounds does (u < −ū → −ū, then u > ū → ū: NaN stays NaN) and
  rounded to float32 (the env's action dtype), as ``compose_force(...).astype(np.float32)``.
  An action that fails the check leaves the error to ``check_unit_action``, so the message
  names the same entry.

tests/formation_rl/test_action_maps.py compares it with the numpy path.
"""

from __future__ import annotations

import numpy as np
from numba import njit

Array = np.ndarray

#: |a| above this is outside the unit box (check_unit_action's tolerance)
_UNIT = 1.0 + 1e-6


@njit(cache=True)
def _residual(base, a, scale, bound, out) -> bool:
    for k in range(a.shape[0]):
        x = np.float64(a[k])
        if not abs(x) <= _UNIT:  # NaN, ±inf or outside the box: numpy's check raises
            return False
        u = base[k] + scale * x
        if u < -bound:
            u = -bound
        elif u > bound:
            u = bound
        out[k] = np.float32(u)
    return True


def applies(base: Array, action: Array) -> bool:
    """Whether :func:`residual_force` takes these arrays: float64 u^base and a float32 or
    float64 action of the same size, both C-contiguous ndarrays."""
    return (
        type(action) is np.ndarray
        and type(base) is np.ndarray
        and action.dtype in (np.float32, np.float64)
        and base.dtype == np.float64
        and action.size == base.size
        and action.flags.c_contiguous
        and base.flags.c_contiguous
    )


def residual_force(base: Array, action: Array, scale: float, bound: float) -> Array | None:
    """float32 clip(u^base + σ_res · a, ±ū) in ``action``'s shape (needs :func:`applies`), or
    None if an entry of ``a`` is not a valid unit action (the caller's check names it)."""
    out = np.empty(action.shape, np.float32)
    ok = _residual(
        base.reshape(-1), action.reshape(-1), float(scale), float(bound), out.reshape(-1)
    )
    return out if ok else None

"""The optional numba fast path of the residual action map
(``pip install 'formation-envs[fast]'``): :func:`~formation_rl.action_maps.compose_force`'s
residual force u = clip(u^base + σ_res · a, ±ū) in one compiled pass, numpy's numbers bit for
bit.

* :func:`residual_force`: for each entry, a checked as
  :func:`~formation_rl.action_maps.check_unit_action` checks it (finite, |a| ≤ 1 + 10⁻⁶); then
  u = u^base + σ_res · a in float64 (a product, then a sum: no fused multiply-add), clipped as
  numpy's loop for constant bounds does (u < −ū → −ū, then u > ū → ū: NaN stays NaN). An
  action that fails the check leaves the error to ``check_unit_action``, so the message names
  the same entry.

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
        x = a[k]
        if not abs(x) <= _UNIT:  # NaN, ±inf or outside the box: numpy's check raises
            return False
        u = base[k] + scale * x
        if u < -bound:
            u = -bound
        elif u > bound:
            u = bound
        out[k] = u
    return True


def applies(base: Array, action: Array) -> bool:
    """Whether :func:`residual_force` takes these arrays: float64 u^base and a of one shape,
    both C-contiguous ndarrays."""
    return (
        type(action) is np.ndarray
        and type(base) is np.ndarray
        and action.dtype == base.dtype == np.float64
        and action.shape == base.shape
        and action.flags.c_contiguous
        and base.flags.c_contiguous
    )


def residual_force(base: Array, action: Array, scale: float, bound: float) -> Array | None:
    """clip(u^base + σ_res · a, ±ū) (float64, the arrays' shape; needs :func:`applies`), or
    None if an entry of ``a`` is not a valid unit action (the caller's check names it)."""
    out = np.empty(base.shape)
    ok = _residual(
        base.reshape(-1), action.reshape(-1), float(scale), float(bound), out.reshape(-1)
    )
    return out if ok else None

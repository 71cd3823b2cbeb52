"""The optional numba fast path of the conditions' per-step draws: standard normals from each
copy's own ``numpy.random.Generator`` (PCG64) for B copies in one compiled call, instead of one
``standard_normal(out=row)`` call per copy.

The kernel advances each generator's own state in place, exactly as numpy does: PCG64's
128-bit LCG step and XSL-RR output (``next_uint64``), numpy's 256-step ziggurat for the normal
(``random_standard_normal``, its tables as numba's port of numpy ships them) and its
``next_double`` = (next_uint64 >> 11) · 2⁻⁵³. So every draw, and the generator's state after
it, are numpy's bit for bit, and numpy calls on the same generators continue the same stream
(``tests/test_rng_numba.py``). It is used only when every generator is a plain PCG64 and a
self-check against numpy passes once per process; otherwise the per-copy loop runs.
"""

from __future__ import annotations

import ctypes
from collections.abc import Sequence

import numpy as np
from numba import carray, types
from numba.core import cgutils
from numba.extending import intrinsic
from numba.np.random import _constants as zig

from formation_envs.jit import njit

Array = np.ndarray

_KI, _WI, _FI = zig.ki_double, zig.wi_double, zig.fi_double
_R, _INV_R = zig.ziggurat_nor_r, zig.ziggurat_nor_inv_r
_M32 = np.uint64(0xFFFFFFFF)
_MUL_HI = np.uint64(0x2360ED051FC65DA4)  # PCG_DEFAULT_MULTIPLIER_128
_MUL_LO = np.uint64(0x4385DF649FCCF645)
_U1, _U8, _U11, _U32, _U58, _U63 = (np.uint64(k) for k in (1, 8, 11, 32, 58, 63))
_U52 = np.uint64(0x000FFFFFFFFFFFFF)
_UFF = np.uint64(0xFF)


@intrinsic
def _as_pointer(typingctx, address):
    """An integer address as a ``void*`` (for :func:`numba.carray`)."""

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], cgutils.voidptr_t)

    return types.voidptr(address), codegen


@njit(inline="always")
def _next64(s) -> np.uint64:
    """PCG64's next_uint64 on its state s = [state_lo, state_hi, inc_lo, inc_hi]: state ←
    state · M + inc (mod 2¹²⁸), then the XSL-RR output of the new state."""
    lo, hi = s[0], s[1]
    a0, a1 = lo & _M32, lo >> _U32
    b0, b1 = _MUL_LO & _M32, _MUL_LO >> _U32
    p0, p1, p2, p3 = a0 * b0, a0 * b1, a1 * b0, a1 * b1
    mid = (p0 >> _U32) + (p1 & _M32) + (p2 & _M32)
    new_lo = (p0 & _M32) | (mid << _U32)
    new_hi = p3 + (p1 >> _U32) + (p2 >> _U32) + (mid >> _U32) + hi * _MUL_LO + lo * _MUL_HI
    lo2 = new_lo + s[2]
    hi2 = new_hi + s[3] + (_U1 if lo2 < new_lo else np.uint64(0))
    s[0], s[1] = lo2, hi2
    x = hi2 ^ lo2
    rot = hi2 >> _U58
    return (x >> rot) | (x << ((-rot) & _U63))


@njit(inline="always")
def _next_double(s) -> float:
    return np.float64(_next64(s) >> _U11) * (1.0 / 9007199254740992.0)


@njit(inline="always")
def _normal(s, ki, wi, fi) -> float:
    """numpy's ``random_standard_normal``: the 256-step ziggurat."""
    while True:
        r = _next64(s)
        idx = np.intp(r & _UFF)
        r >>= _U8
        sign = r & _U1
        rabs = (r >> _U1) & _U52
        x = np.float64(rabs) * wi[idx]
        if sign:
            x = -x
        if rabs < ki[idx]:
            return x
        if idx == 0:
            while True:
                xx = -_INV_R * np.log1p(-_next_double(s))
                yy = -np.log1p(-_next_double(s))
                if yy + yy > xx * xx:
                    if (rabs >> _U8) & _U1:
                        return -(_R + xx)
                    return _R + xx
        elif (fi[idx - 1] - fi[idx]) * _next_double(s) + fi[idx] < np.exp(-0.5 * x * x):
            return x


@njit
def _fill(addresses, out, ki, wi, fi):
    for b in range(addresses.shape[0]):
        s = carray(_as_pointer(addresses[b]), (4,), np.uint64)
        for j in range(out.shape[1]):
            out[b, j] = _normal(s, ki, wi, fi)


class NormalDraws:
    """Row k of ``out`` ← ``rngs[k].standard_normal(out=out[k])`` for every k, compiled."""

    def __init__(self) -> None:
        self._rngs: tuple[np.random.Generator, ...] = ()  # kept alive: their states are read
        self._addresses: Array | None = None  # None: these generators take numpy's loop

    def fill(self, rngs: Sequence[np.random.Generator], out: Array) -> bool:
        """Fill ``out`` (B, m) from the B generators; False (nothing drawn) where the kernel
        does not serve them (:func:`usable`)."""
        current = tuple(rngs)
        if current != self._rngs:  # by identity: Generators have no __eq__
            self._rngs = current
            self._addresses = _addresses(current) if usable(current) else None
        if self._addresses is None or out.shape[0] != len(current) or out.dtype != np.float64:
            return False
        _fill(self._addresses, out, _KI, _WI, _FI)
        return True


def _addresses(rngs: Sequence[np.random.Generator]) -> Array:
    """The address of each PCG64's 128-bit (state, increment) pair (numpy's ``pcg64_state``
    points to it first), (B,) int64."""
    return np.array(
        [
            ctypes.cast(r.bit_generator.ctypes.state_address, ctypes.POINTER(ctypes.c_void_p))[0]
            for r in rngs
        ],
        dtype=np.int64,
    )


def usable(rngs: Sequence[np.random.Generator]) -> bool:
    """Whether :class:`NormalDraws` serves these generators: plain PCG64 ``Generator``\\ s, and
    the kernel passed :func:`self_check` in this process."""
    return (
        all(
            type(r) is np.random.Generator and type(r.bit_generator) is np.random.PCG64
            for r in rngs
        )
        and self_check()
    )


_CHECKED: list[bool] = []


def self_check() -> bool:
    """Once per process: the kernel's draws and final states equal numpy's on fresh
    generators (20,000 normals each, the ziggurat's rare branches included)."""
    if not _CHECKED:
        mine = [np.random.default_rng(s) for s in (1, 2, 3)]
        ref = [np.random.default_rng(s) for s in (1, 2, 3)]
        got = np.empty((3, 20000))
        _fill(_addresses(mine), got, _KI, _WI, _FI)
        want = np.stack([r.standard_normal(20000) for r in ref])
        same_states = all(
            a.bit_generator.state == b.bit_generator.state for a, b in zip(mine, ref, strict=True)
        )
        _CHECKED.append(bool(got.tobytes() == want.tobytes() and same_states))
    return _CHECKED[0]

"""The compiled side of the constraint types: vector helpers for their formulas and the one
dispatch from a kind code to a type's formula.

Every type module defines two compiled formulas beside its spec (:class:`ConstraintSpec`'s
``error_kernel`` and ``force_kernel``), on vectors held as 3-tuples (entries past the dimension
d are 0):

* ``error(r1, r2, target, vertex, d) -> e``: the error a member computes from its relative
  measurements r1 = q_o1 − q_a, r2 = q_o2 − q_a and its slot target (``vertex``: it is the
  constraint's first member). The constraint's own error is this from the first member.
* ``force(e, r1, w1, r2, w2, vertex, D, d) -> u``: the passivity law's force on the observing
  agent from one slot, its row of −Jᵀ(e + D J q̇) (w = the relative velocities).

The kind code of a type is its position in the registry (``constraints.KINDS``);
:func:`dispatch_error` and :func:`dispatch_force` turn the registered types' formulas into one
compiled ``f(code, …)`` each.
Sums add left to right from 0.0, as numpy's reductions over fewer than 8 entries do.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from formation_envs.constraints.kernels import TINY
from formation_envs.jit import njit

Vec = tuple[float, float, float]


@njit(inline="always")
def dot(a, b, d: int) -> float:
    """aᵀb over the first d entries."""
    s = 0.0 + a[0] * b[0] + a[1] * b[1]
    return s + a[2] * b[2] if d == 3 else s


@njit(inline="always")
def norm_floor(a, d: int) -> float:
    """|a|, floored at :data:`~formation_envs.constraints.kernels.TINY` (NaN stays NaN)."""
    r = np.sqrt(dot(a, a, d))
    return r if r != r or r >= TINY else TINY


@njit(inline="always")
def sub(a, b):
    """a − b."""
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


@njit(inline="always")
def scale(a, s: float):
    """s·a."""
    return (a[0] * s, a[1] * s, a[2] * s)


@njit(inline="always")
def divide(a, s: float):
    """a/s."""
    return (a[0] / s, a[1] / s, a[2] / s)


@njit(inline="always")
def neg(a):
    """−a."""
    return (-a[0], -a[1], -a[2])


@njit(inline="always")
def project(s, x, d: int):
    """P_s x = x − s (sᵀx) for a unit vector s."""
    return sub(x, scale(s, dot(s, x, d)))


@njit(inline="always")
def load(x, start: int, d: int):
    """x[start : start + d] as a 3-tuple."""
    return (x[start], x[start + 1], x[start + 2] if d == 3 else 0.0)


def dispatch_error(formulas: Sequence[Callable], first: int = 0) -> Callable:
    """One compiled ``error(code, r1, r2, target, vertex, d) = formulas[code](r1, …, d)``: an
    if-chain over the codes whose calls numba inlines (fixed when the chain is built)."""
    head = formulas[0]
    if len(formulas) == 1:

        @njit(inline="always")
        def last(code, r1, r2, target, vertex, d):
            return head(r1, r2, target, vertex, d)

        return last
    rest = dispatch_error(formulas[1:], first + 1)

    @njit(inline="always")
    def call(code, r1, r2, target, vertex, d):
        if code == first:
            return head(r1, r2, target, vertex, d)
        return rest(code, r1, r2, target, vertex, d)

    return call


def dispatch_force(formulas: Sequence[Callable], first: int = 0) -> Callable:
    """One compiled ``force(code, e, r1, w1, r2, w2, vertex, D, d)``, as
    :func:`dispatch_error`."""
    head = formulas[0]
    if len(formulas) == 1:

        @njit(inline="always")
        def last(code, e, r1, w1, r2, w2, vertex, damping, d):
            return head(e, r1, w1, r2, w2, vertex, damping, d)

        return last
    rest = dispatch_force(formulas[1:], first + 1)

    @njit(inline="always")
    def call(code, e, r1, w1, r2, w2, vertex, damping, d):
        if code == first:
            return head(e, r1, w1, r2, w2, vertex, damping, d)
        return rest(code, e, r1, w1, r2, w2, vertex, damping, d)

    return call

"""The one ``njit`` of the package: numba's compiler with its on-disk cache when it can be used.

Compiled functions are cached on disk (``cache=True``) so that only the first process pays
the compile time. Where numba finds no writable cache location (a read-only install with a
read-only ``$HOME`` and ``$NUMBA_CACHE_DIR``) numba's own ``cache=True`` raises at import
("no locator available"); :func:`njit` then warns once (:class:`CacheWarning`) and compiles
without the cache, so the environments still work. The first compile of a process is
announced once on stderr with its expected duration; a process that loads every kernel from
the cache compiles nothing and prints nothing.
"""

from __future__ import annotations

import sys
import warnings
from collections.abc import Callable
from typing import Any

import numba
from numba.core import event

#: Expected duration of the first compile of every kernel, announced before it starts.
COLD_COMPILE_SECONDS = 30

_state = {"warned": False, "announced": False, "cached": True}
_ours: set[int] = set()  # ids of the dispatchers made by njit


class CacheWarning(UserWarning):
    """numba's on-disk cache is unusable: kernels are compiled in every process."""


class _Announcer(event.Listener):
    """Prints one line when numba starts compiling (not loading from the cache) one of ours."""

    def on_start(self, ev: event.Event) -> None:
        data = ev.data or {}
        if _state["announced"] or id(data.get("dispatcher")) not in _ours:
            return
        _state["announced"] = True
        later = "later runs load them from the cache" if _state["cached"] else "in every process"
        print(
            f"formation_envs: compiling the numba kernels (up to about {COLD_COMPILE_SECONDS} s;"
            f" {later})",
            file=sys.stderr,
            flush=True,
        )

    def on_end(self, ev: event.Event) -> None:
        pass


event.register("numba:compile", _Announcer())


def njit(fn: Callable | None = None, **options: Any) -> Any:
    """``numba.njit(fn, cache=True, **options)``, without the cache where numba cannot write
    one (then a :class:`CacheWarning`, once per process). Usable bare or with options."""
    if fn is None:
        return lambda f: njit(f, **options)
    try:
        dispatcher = numba.njit(cache=True, **options)(fn)
    except RuntimeError as exc:
        if "no locator available" not in str(exc):
            raise
        if not _state["warned"]:
            _state["cached"] = False
            _state["warned"] = True
            warnings.warn(
                "numba cannot write its cache (no writable location: set NUMBA_CACHE_DIR to a "
                "writable directory); the kernels are compiled in every process",
                CacheWarning,
                stacklevel=2,
            )
        dispatcher = numba.njit(**options)(fn)
    _ours.add(id(dispatcher))
    return dispatcher

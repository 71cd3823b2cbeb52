"""The one ``njit`` of the package: numba's compiler with its on-disk cache when it can be used.

Compiled functions are cached on disk (``cache=True``) so that only the first process pays the
compile time. numba's own cache checks only the source file of the cached function, but a
compiled function carries the code of every compiled function it calls (the fused step calls
each constraint type's formulas, which live in the types' modules): so the cache index of every
function made here is stamped with a hash of every ``.py`` file of the package it belongs to and
of ``formation_envs`` (:func:`package_stamp`), and editing any of them recompiles on the next
import instead of loading stale machine code. Where numba finds no writable cache location (a
read-only install with a read-only ``$HOME`` and ``$NUMBA_CACHE_DIR``) numba's own
``cache=True`` raises at import ("no locator available"); :func:`njit` then warns once
(:class:`CacheWarning`) and compiles without the cache, so the environments still work. The
first compile of a process is announced once on stderr with its expected duration; a process
that loads every kernel from the cache compiles nothing and prints nothing.
"""

from __future__ import annotations

import functools
import hashlib
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numba
from numba.core import caching, event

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

_HOME = Path(__file__).resolve().parent  # formation_envs/


@functools.cache
def _tree_hash(root: Path) -> bytes:
    """sha256 over the relative paths and contents of every ``.py`` file under ``root``."""
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    return h.digest()


def package_stamp(py_file: str) -> bytes:
    """The source stamp of a function defined in ``py_file``: the tree hashes of its top-level
    package and of ``formation_envs`` (read once per process)."""
    path = Path(py_file).resolve()
    top = path.parent
    while (top.parent / "__init__.py").exists():
        top = top.parent
    roots = sorted({top, _HOME}) if (top / "__init__.py").exists() else [path.parent, _HOME]
    return b"".join(_tree_hash(r) for r in roots) + path.read_bytes()


@functools.cache
def _stamped(locator: type) -> type:
    """``locator`` with :func:`package_stamp` as its source stamp."""

    class Stamped(locator):
        def get_source_stamp(self):
            return package_stamp(self._py_file)

    Stamped.__name__ = Stamped.__qualname__ = f"Stamped{locator.__name__}"
    return Stamped


class _StampedImpl(caching.CompileResultCacheImpl):
    """numba's cache implementation; the source-file locator it picks (its own choice, or
    ``$NUMBA_CACHE_LOCATOR_CLASSES``') stamps with :func:`package_stamp`."""

    def __init__(self, py_func: Callable) -> None:
        super().__init__(py_func)
        if isinstance(self._locator, caching._SourceFileBackedLocatorMixin):
            self._locator.__class__ = _stamped(type(self._locator))


class _StampedCache(caching.FunctionCache):
    """numba's function cache, its index stamped by :func:`package_stamp`."""

    _impl_class = _StampedImpl


def njit(fn: Callable | None = None, **options: Any) -> Any:
    """``numba.njit(fn, cache=True, **options)``, without the cache where numba cannot write
    one (then a :class:`CacheWarning`, once per process). Usable bare or with options."""
    if fn is None:
        return lambda f: njit(f, **options)
    dispatcher = numba.njit(**options)(fn)
    try:
        dispatcher._cache = _StampedCache(fn)  # what cache=True sets, with the wider stamp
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
    _ours.add(id(dispatcher))
    return dispatcher

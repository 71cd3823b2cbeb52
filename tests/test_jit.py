"""formation_envs.jit: a cached kernel that calls a formula from another module is recompiled
when that module changes (numba's own cache would load the stale machine code)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

_LOOP = "{decorator}\nfrom kpkg.formula import f\n\n\n@njit\ndef g(x):\n    return 2.0 * f(x)\n"


def _package(tmp_path: Path, decorator: str) -> Path:
    pkg = tmp_path / "kpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "formula.py").write_text(f"{decorator}\n\n\n@njit\ndef f(x):\n    return x + 1.0\n")
    (pkg / "loop.py").write_text(_LOOP.format(decorator=decorator))
    return pkg


def _run(tmp_path: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)])}
    env.pop("NUMBA_CACHE_DIR", None)  # the cache goes to kpkg/__pycache__
    code = "from kpkg.loop import g; print(g(1.0))"
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300
    )
    assert done.returncode == 0, done.stderr
    return done


@pytest.mark.parametrize(
    ("decorator", "fresh"),
    [
        ("from formation_envs.jit import njit", True),
        ("import numba\nnjit = numba.njit(cache=True)", False),  # the obstacle itself
    ],
    ids=["formation_envs.jit", "numba-cache"],
)
def test_editing_a_called_formula_recompiles_the_cached_caller(tmp_path, decorator, fresh):
    """g (cached, in loop.py) calls f (formula.py): after an edit of formula.py alone, g gives
    the new formula's value with formation_envs.jit; numba's plain cache keeps the old one."""
    pkg = _package(tmp_path, decorator)
    assert _run(tmp_path).stdout.split() == ["4.0"]
    assert list((pkg / "__pycache__").glob("loop.g-*.nbi")), "g was not cached"
    (pkg / "formula.py").write_text(f"{decorator}\n\n\n@njit\ndef f(x):\n    return x + 10.0\n")
    got = _run(tmp_path).stdout.split()
    assert got == (["22.0"] if fresh else ["4.0"])


def test_an_unchanged_package_loads_from_the_cache(tmp_path):
    """Nothing edited: the second process compiles nothing (no announcement)."""
    _package(tmp_path, "from formation_envs.jit import njit")
    first = _run(tmp_path)
    assert first.stderr.count("compiling the numba kernels") == 1
    assert _run(tmp_path).stderr == ""

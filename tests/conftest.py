"""Generic fixtures shared by the test suite.

Parametrisation comes from the package's own registries (``TASKS``, ``TASK_MODULES``,
``GYM_IDS``), so a newly registered task or preset is tested without editing any test:

* ``task_name``     — every task in ``formation_envs.TASKS``;
* ``task_preset``   — every ``(task, preset)`` pair, preset ``None`` (random start) included;
* ``gym_id``        — every id in ``formation_envs.GYM_IDS``;
* ``gym_id_preset`` — every ``(gym id, preset)`` pair.

Plus ``rng`` (a seeded numpy Generator) and ``task_module`` (the imported PettingZoo module of
``task_name``). Matplotlib is forced onto the headless Agg backend for the whole session.
"""

from __future__ import annotations

import importlib
import os
import zlib

os.environ.setdefault("MPLBACKEND", "Agg")  # before anything imports matplotlib

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import formation_envs  # noqa: E402


def _presets(task: str) -> list[str | None]:
    return [None, *formation_envs.TASKS[task].presets]


def _task_presets() -> list[tuple[str, str | None]]:
    return [(t, p) for t in formation_envs.TASKS for p in _presets(t)]


def _gym_id_presets() -> list[tuple[str, str | None]]:
    return [(g, p) for g, t in formation_envs.GYM_IDS.items() for p in _presets(t)]


def _label(case: tuple[str, str | None]) -> str:
    return f"{case[0]}-{case[1] or 'random'}"


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    names = metafunc.fixturenames
    if "task_name" in names:
        metafunc.parametrize("task_name", list(formation_envs.TASKS))
    if "task_preset" in names:
        cases = _task_presets()
        metafunc.parametrize("task_preset", cases, ids=[_label(c) for c in cases])
    if "gym_id" in names:
        metafunc.parametrize("gym_id", list(formation_envs.GYM_IDS))
    if "gym_id_preset" in names:
        cases = _gym_id_presets()
        metafunc.parametrize("gym_id_preset", cases, ids=[_label(c) for c in cases])


@pytest.fixture
def rng(request: pytest.FixtureRequest) -> np.random.Generator:
    """A numpy Generator seeded from the test's node id (reproducible, distinct per test)."""
    return np.random.default_rng([zlib.crc32(request.node.nodeid.encode()), 20240607])


@pytest.fixture
def task_module(task_name: str):
    """The PettingZoo module (``formation_envs.<task>_v0``) of ``task_name``."""
    return importlib.import_module(formation_envs.TASK_MODULES[task_name])

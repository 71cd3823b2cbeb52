"""The trained policies shipped under models/ (README, "Shipped policies") reproduce the
benchmark's rows.

One model of each mode present on the main job's task, distance, is evaluated through
``baselines.evaluate`` on the benchmark's episodes: every episode's termination and success
must equal the row of ``docs/data/rl_benchmark/<task>-<conditions>.csv`` (the page's data) for
that mode and seed, and its cost must match to ``COST_RTOL``. The rows were computed on another
machine, and torch's float32 kernels round differently on other CPUs: measured on 2026-12-19
(docs/model_drift.md), the 30 seed-0 models' episode costs differed from their rows by
per-model medians of 1e-9 to 2e-8 relative, on distance/hard by at most 5e-8; a wrong model,
statistics file, action map or episode seed moves them by orders of magnitude more. (On tasks
where agents can collide, angle and heterogeneous above all, a few episodes are chaotic and
differed by up to 10%, so they are not the check.) Skipped, with the reason, while no models
have been exported yet (``python scripts/rl_benchmark.py --export-models models``).

The checked conditions are "nominal": the "hard" rows were evaluated under the conditions'
previous per-step noise stream (numpy's generators; now the counter-based stream of
``formation_envs.seeding``), so the hard models meet other noise samples on the same episodes,
and ``scripts/rl_benchmark.py`` regenerates those rows only with the 45 hard runs retrained
(their stored env fingerprint no longer matches). Nominal draws nothing per step, so its rows
are exact as before. The distance/hard models are kept as a strict expected failure: when
their rows are regenerated the test passes, fails as XPASS, and the mark is to be removed."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from formation_rl.runs import EXPORT_FILES, RUN_JSON

ROOT = Path(__file__).resolve().parents[2]
MODELS = ROOT / "models"
DATA = ROOT / "docs" / "data" / "rl_benchmark"


#: The task and conditions whose shipped models are checked (the main job's task: no
#: collisions; nominal: its rows are exact under the current noise stream, module docstring).
CHECKED = "distance-nominal"
#: Shipped models whose rows predate the current noise stream (module docstring).
STALE = "distance-hard"
#: Relative tolerance on an episode's cost against the committed row (module docstring).
COST_RTOL = 1e-6


def one_model_per_mode(group: str = CHECKED) -> list[Path]:
    found: dict[str, Path] = {}
    for run in sorted(MODELS.glob(f"{group}-*/{RUN_JSON}")):
        mode = json.loads(run.read_text())["config"]["mode"]
        found.setdefault(mode, run.parent)
    return list(found.values())


_STALE_MARK = pytest.mark.xfail(
    strict=True,
    reason="the hard rows were evaluated under the previous noise stream; regenerating them "
    "needs the benchmark's hard runs retrained (module docstring)",
)
SHIPPED = one_model_per_mode()
SHIPPED_ALL = SHIPPED + [pytest.param(m, marks=_STALE_MARK) for m in one_model_per_mode(STALE)]


@pytest.mark.skipif(
    not SHIPPED,
    reason="no shipped policies under models/ yet: the full benchmark has not been exported "
    "(python scripts/rl_benchmark.py --export-models models)",
)
@pytest.mark.parametrize("model", SHIPPED_ALL, ids=lambda p: p.name)
def test_shipped_model_reproduces_its_benchmark_row(model):
    pytest.importorskip("stable_baselines3")
    from formation_rl import report

    assert sorted(p.name for p in model.iterdir()) == sorted(EXPORT_FILES)
    cfg = json.loads((model / RUN_JSON).read_text())["config"]
    assert model.name == f"{cfg['task']}-{cfg['conditions']}-{cfg['mode']}-seed{cfg['seed']}"
    # the page's data and the model's row must exist, with consecutive episode seeds
    row, k, metrics = report.replay_row(model, DATA)
    np.testing.assert_allclose([m.cost for m in metrics], row.cost[k], rtol=COST_RTOL)
    assert [m.terminated for m in metrics] == row.terminated[k].tolist()
    assert [m.success for m in metrics] == row.success[k].tolist()

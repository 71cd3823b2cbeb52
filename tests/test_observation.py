"""Observation builders: the per-edge fast paths (and the batch-last one at large batches) give
exactly the numbers of the slot-by-slot reference builder."""

from __future__ import annotations

import numpy as np
import pytest

from formation_envs import TASKS
from formation_envs.config import make_config
from formation_envs.observation import ObservationBuilder
from formation_envs.shapes import ring, triangulated

TASK_NAMES = sorted(TASKS)


@pytest.mark.parametrize(
    "make",
    [
        lambda: ring(40),
        lambda: triangulated(30, "bearing"),
        *(lambda t=t: make_config(t).formation for t in TASK_NAMES),
    ],
)
@pytest.mark.parametrize("batch", [4, 70])
def test_fast_observations_equal_the_reference_builder(make, batch):
    """The per-edge fast paths give the same numbers as the slot-by-slot reference."""
    formation = make()
    builder = ObservationBuilder(formation)
    rng = np.random.default_rng(0)
    shape = (batch, formation.n_agents, formation.dim)
    v = rng.normal(size=(batch, formation.dim))
    for _ in range(2):
        q = formation.reference_positions + rng.normal(scale=0.3, size=shape)
        qdot = rng.normal(size=shape)
        want = builder.build_generic(q, qdot, v)
        np.testing.assert_array_equal(builder.build(q, qdot, v), want)
        np.testing.assert_array_equal(
            builder.build(q, qdot, v, dtype=np.float32), want.astype(np.float32)
        )

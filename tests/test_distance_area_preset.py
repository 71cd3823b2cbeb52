"""The distance task's ``paper_area`` preset (example 2 plus two signed areas): rigid, and it
converges from the paper's q(0) to the intended diamond, where the plain distance preset folds
agents 1 and 3 together."""

from __future__ import annotations

import numpy as np
import pytest

from baselines import PassivityController
from baselines.rollout import rollout
from formation_envs import TASKS, distance_v0


def test_the_preset_is_rigid():
    report = TASKS["distance"].presets["paper_area"].formation.rigidity()
    assert report.is_rigid and report.n_constraints == 7 and report.trivial_motions == 3


def _final(preset: str):
    env = distance_v0.parallel_env(preset=preset)
    trace = rollout(env, PassivityController(env), [0], record_states=True)[0]
    q = np.asarray(trace.positions[-1])
    return env.unwrapped.config.formation, q, trace


def test_paper_area_preset_reaches_the_intended_diamond():
    f, q, trace = _final("paper_area")
    assert f.max_error(q)[0] < 1e-6
    assert np.linalg.norm(q[0] - q[2]) == pytest.approx(2.0, abs=1e-6)  # paper |q1 − q3| = 2
    h = np.array(trace.info["hamiltonian"])
    assert np.all(np.diff(h) <= 1e-12)


def test_plain_distance_preset_folds_agents_1_and_3():
    f, q, _ = _final("paper")
    assert f.max_error(q)[0] < 1e-6
    assert np.linalg.norm(q[0] - q[2]) < 1e-3

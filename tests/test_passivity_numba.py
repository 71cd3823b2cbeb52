"""The compiled passivity law (baselines.passivity_numba, each slot by its type's compiled
force term) gives the numpy reference's numbers (tests/passivity_reference.py) bit for bit in 2-D
on every task and preset, on states along closed-loop episodes under "hard" and on perturbed
measurements, and within round-off in 3-D."""

from __future__ import annotations

import numpy as np
import passivity_reference
import pytest
from test_passivity import same_numbers

from baselines import Gains, PassivityController, formation_force, velocity_force
from formation_envs import TASKS
from formation_envs.config import make_config
from formation_envs.constraints import REGISTRY
from formation_envs.engine import Engine

pytest.importorskip("numba", reason="the kernel needs numba")

PRESETS = [(t, p) for t in sorted(TASKS) for p in sorted(TASKS[t].presets)]
#: a distinct D per registered type
GAINS = Gains(**{s.damping_gain: 0.7 + 0.3 * k for k, s in enumerate(REGISTRY.values())})


numpy_force = passivity_reference.formation_force


def closed_loop_observations(task: str, preset: str, steps: int = 40) -> tuple:
    """Float64 observations of 6 copies along a baseline episode under "hard" (failures,
    masked slots, saturation, noise), every 5 steps."""
    cfg = make_config(task, preset=preset, conditions="hard", max_steps=steps)
    eng = Engine(cfg, 6)
    for c in range(6):
        eng.seed(100 + c, c)
    eng.reset()
    ctrl = PassivityController.from_config(cfg)
    seen = []
    for k in range(steps - 1):
        obs = eng.last_obs.astype(float)
        if k % 5 == 0:
            seen.append(obs)
        eng.step(ctrl.batch(obs))
    return cfg.layout, np.stack(seen)


@pytest.mark.parametrize(("task", "preset"), PRESETS)
def test_kernel_equals_numpy_bit_for_bit(task, preset):
    layout, obs = closed_loop_observations(task, preset)
    got, want = formation_force(layout, obs, GAINS), numpy_force(layout, obs, GAINS)
    assert got.shape == want.shape and got.tobytes() == want.tobytes()
    # measurements far from the episode's: every field but the one-hots, masks and is_vertex
    rng = np.random.default_rng(0)
    fixed = np.zeros(layout.size, dtype=bool)
    for k in range(layout.max_degree):
        start = layout.slots.start + k * layout.slot_size
        for name in ("mask", "kind", "is_vertex"):
            sl = layout.slot_offsets[name]
            fixed[start + sl.start : start + sl.stop] = True
    for scale in (1e-9, 1e-3, 1.0, 1e3):
        noisy = obs + np.where(fixed, 0.0, scale * rng.standard_normal(obs.shape))
        got, want = formation_force(layout, noisy, GAINS), numpy_force(layout, noisy, GAINS)
        assert got.tobytes() == want.tobytes(), scale


def test_kernel_on_non_finite_and_signed_zero_entries():
    """inf, NaN and −0 anywhere (one-hots and masks included): the same numbers, NaN where
    numpy has NaN."""
    layout, obs = closed_loop_observations("heterogeneous", "paper")
    rng = np.random.default_rng(1)
    flat = obs.copy().reshape(-1)
    hit = rng.integers(0, flat.size, flat.size // 8)
    flat[hit] = rng.choice(np.array([np.inf, -np.inf, np.nan, -0.0, 0.0]), hit.size)
    bad = flat.reshape(obs.shape)
    with np.errstate(all="ignore"):
        got, want = formation_force(layout, bad, GAINS), numpy_force(layout, bad, GAINS)
    assert np.isnan(want).any() and same_numbers(got, want)


@pytest.mark.parametrize("task", ["displacement", "distance", "bearing"])
def test_kernel_in_3d_and_on_float32(task):
    """3-D formations (the edge types) within round-off of the reference, float32 observations
    as their float64 values."""
    cfg = make_config(task, n_agents=5, dim=3, conditions="hard", max_steps=12)
    eng = Engine(cfg, 3)
    for c in range(3):
        eng.seed(40 + c, c)
    eng.reset()
    rng = np.random.default_rng(2)
    for _ in range(8):
        eng.step(rng.uniform(-1.0, 1.0, (3, cfg.n_agents, 3)))
    obs = eng.last_obs
    got, want = formation_force(cfg.layout, obs, GAINS), numpy_force(cfg.layout, obs, GAINS)
    assert got.shape == (3, cfg.n_agents, 3) and np.abs(want).max() > 0
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
    assert formation_force(cfg.layout, obs.astype(np.float64), GAINS).tobytes() == got.tobytes()


@pytest.mark.parametrize(("task", "preset"), PRESETS)
def test_controller_batch_is_numpys_bit_for_bit(task, preset):
    """PassivityController.batch in one compiled pass (u^v + u^f, the action scale, the clip to
    the action space) equals the numpy velocity term plus the reference u^f, scaled and
    clipped by numpy: float32 and float64 observations, normalised actions, the printed sign,
    clipping off, and forces far beyond the bounds."""
    layout, obs = closed_loop_observations(task, preset, steps=12)
    big = obs.copy()
    big[..., layout.velocity_error] *= 1e3  # |u| far beyond max_force: the clip binds
    cases = [
        ({}, {}),
        ({"normalize_actions": True}, {}),
        ({}, {"printed_sign": True}),
        ({}, {"clip": False}),
    ]
    for cfg_kw, ctrl_kw in cases:
        cfg = make_config(task, preset=preset, conditions="hard", friction=0.25, **cfg_kw)
        ctrl = PassivityController.from_config(cfg, GAINS, **ctrl_kw)  # D^r v* ≠ 0
        for o in (obs, big, obs.astype(np.float32)):
            got = ctrl.batch(o)
            o64 = o.astype(np.float64)
            u = velocity_force(
                layout, o64, GAINS, ctrl.friction, ctrl.target_velocity,
                printed_sign=ctrl.printed_sign,
            ) + numpy_force(layout, o64, GAINS)  # fmt: skip
            want = ctrl._finish(o64, u)
            assert got.shape == want.shape and got.tobytes() == want.tobytes(), (cfg_kw, ctrl_kw)
    assert np.abs(PassivityController.from_config(cfg, GAINS).batch(big)).max() == cfg.max_force

"""The numba kernel of the passivity law's formation force (baselines.passivity_numba) gives
the numpy terms' numbers bit for bit on every task and preset, on states along closed-loop
episodes under "hard" and on perturbed measurements; formation_force uses it only where it
applies."""

from __future__ import annotations

import numpy as np
import pytest
from test_passivity import same_numbers

import baselines.passivity as passivity
from baselines import Gains, PassivityController, formation_force
from formation_envs import TASKS
from formation_envs.config import make_config
from formation_envs.engine import Engine
from formation_envs.observation import ObservationLayout

pytest.importorskip("numba", reason="the kernel needs numba")

PRESETS = [(t, p) for t in sorted(TASKS) for p in sorted(TASKS[t].presets)]
GAINS = Gains(D_f=1.3, D_d=0.7, D_b=1.1, d_a=2.5, D_s=0.9)  # a distinct D per type


def numpy_force(layout, obs, gains):
    """formation_force on the numpy path (the reference)."""
    saved = passivity._kernel_tables
    passivity._kernel_tables = lambda *_: None
    try:
        return formation_force(layout, obs, gains)
    finally:
        passivity._kernel_tables = saved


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
    assert passivity._kernel_tables(layout, GAINS) is not None  # the kernel runs here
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


def test_where_numpy_computes(monkeypatch):
    """numpy's path for float32 input, a 3-D layout and a replaced force term (the kernel is
    not called); the kernel's otherwise."""
    from baselines import passivity_numba

    layout, obs = closed_loop_observations("distance", "paper", steps=8)
    want = numpy_force(layout, obs, GAINS)
    kernel, calls = passivity_numba.formation_force, []
    monkeypatch.setattr(
        passivity_numba, "formation_force", lambda *a: calls.append(1) or kernel(*a)
    )
    formation_force(layout, obs, GAINS)
    assert calls == [1]
    formation_force(layout, obs.astype(np.float32), GAINS)  # float32 terms: numpy's
    layout3 = ObservationLayout(3, layout.max_degree, layout.n_kinds)
    formation_force(layout3, np.zeros((2, 3, layout3.size)), GAINS)
    monkeypatch.setitem(
        passivity.FORCE_TERMS, "distance", lambda f, d: passivity._BUILT_IN["distance"](f, d)
    )
    assert formation_force(layout, obs, GAINS).tobytes() == want.tobytes()
    assert calls == [1]


@pytest.mark.parametrize(("task", "preset"), PRESETS)
def test_controller_batch_is_numpys_bit_for_bit(task, preset, monkeypatch):
    """PassivityController.batch in one compiled pass (u^v + u^f, the action scale, the clip to
    the action space) equals its numpy path: float32 and float64 observations, normalised
    actions, the printed sign, clipping off, and forces far beyond the bounds."""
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
            with monkeypatch.context() as m:  # numpy's path
                m.setattr(passivity, "_kernel_applies", lambda layout: False)
                want = ctrl.batch(o)
            assert got.shape == want.shape and got.tobytes() == want.tobytes(), (cfg_kw, ctrl_kw)
    assert np.abs(PassivityController.from_config(cfg, GAINS).batch(big)).max() == cfg.max_force

"""formation_rl.action_maps: default scales, validation and the composed force."""

from __future__ import annotations

import numpy as np
import pytest

from formation_envs.config import make_config
from formation_rl.action_maps import (
    RESIDUAL_SCALE,
    ActionMap,
    compose_force,
    default_scales,
    make_action_map,
)


def test_default_scales_follow_the_actuator_limit():
    nominal = make_config("distance")
    assert default_scales(nominal) == (RESIDUAL_SCALE, nominal.max_force)
    tight = make_config("distance", force_limit=0.5)
    assert default_scales(tight) == (0.5, 0.5)
    assert make_action_map(tight, tight.max_force, "pure").scale == 0.5
    assert make_action_map(tight, tight.max_force, "residual", scale=0.2).scale == 0.2


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"mode": "both"}, "mode must be one of"),
        ({"scale": 0.0}, "scale must be a finite number > 0"),
        ({"scale": float("nan")}, "scale must be a finite number > 0"),
        ({"bound": -1.0}, "bound must be a finite number > 0"),
        ({"mode": "pure", "augment": True}, "needs mode='residual'"),
        ({"mode": "pure", "scale": 3.0}, "exceeds the force bound"),
    ],
)
def test_action_map_rejects_bad_settings(bad, match):
    kw = {"mode": "residual", "scale": 1.0, "bound": 2.0, **bad}
    with pytest.raises(ValueError, match=match):
        ActionMap(**kw)


def test_compose_force_clips_the_sum_and_rejects_bad_actions():
    amap = ActionMap("residual", 1.0, 2.0)
    np.testing.assert_array_equal(
        compose_force(amap, np.array([[1.5, -1.9]]), np.array([[1.0, -1.0]])), [[2.0, -2.0]]
    )
    pure = ActionMap("pure", 0.5, 2.0)
    np.testing.assert_array_equal(
        compose_force(pure, None, np.array([[1.0, -0.5]])), [[0.5, -0.25]]
    )
    with pytest.raises(ValueError, match="outside the unit box"):
        compose_force(amap, np.zeros((1, 2)), np.array([[1.5, 0.0]]))
    with pytest.raises(ValueError, match="not finite"):
        compose_force(amap, np.zeros((1, 2)), np.array([[np.nan, 0.0]]))


def test_normalised_env_actions_are_refused_with_a_reason():
    from formation_envs.config import make_config
    from formation_rl.action_maps import make_action_map

    cfg = make_config("distance", normalize_actions=True)
    with pytest.raises(ValueError, match="normalize_actions=False"):
        make_action_map(cfg, 1.0)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_compiled_residual_force_is_numpys(dtype, monkeypatch):
    """formation_rl.action_maps_numba gives the numpy path's force bit for bit: sums inside
    and beyond ±ū, actions at the unit box's edge and its tolerance, a NaN baseline, actions
    that were float32 (a learner's) or float64."""
    kernel = pytest.importorskip("formation_rl.action_maps_numba")
    rng = np.random.default_rng(7)
    amap = ActionMap("residual", 0.7, 2.0)
    base = rng.normal(scale=2.0, size=(16, 4, 2))
    base[0, 0] = [np.nan, 2.0]
    base[1, 1] = [-2.0, 2.0]
    a = rng.uniform(-1, 1, size=(16, 4, 2)).astype(dtype)
    a[0, 3] = [1.0, -1.0]
    a[1, 0] = [1.0 + 9e-7, -(1.0 + 9e-7)]  # inside the check's tolerance
    a[1, 2] = [0.0, -0.0]
    a = a.astype(float)
    assert kernel.applies(base, a)
    got = kernel.residual_force(base, a, amap.scale, amap.bound)
    assert np.array_equal(compose_force(amap, base, a), got, equal_nan=True)  # the kernel's
    monkeypatch.setenv("FORMATION_ENVS_BACKEND", "numpy")
    want = compose_force(amap, base, a)
    np.testing.assert_array_equal(got, want)
    assert np.signbit(got).tolist() == np.signbit(want).tolist()


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1.5, -(1 + 2e-6)])
def test_compiled_residual_force_leaves_invalid_actions_to_the_check(bad):
    kernel = pytest.importorskip("formation_rl.action_maps_numba")
    base = np.zeros((2, 3, 2))
    a = np.zeros((2, 3, 2))
    a[1, 1, 1] = bad
    assert kernel.residual_force(base, a, 1.0, 2.0) is None

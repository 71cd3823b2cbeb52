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

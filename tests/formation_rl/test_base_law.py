"""--base (the gains of u^base: paper or tuned) and --zero-init (a zero action output)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from baselines.passivity import Gains  # noqa: E402
from formation_rl.baseline import base_gains, baseline_controller  # noqa: E402
from formation_rl.config import TrainConfig  # noqa: E402

TUNED = Gains.tuned("displacement", "hard")


def tiny(**kw) -> TrainConfig:
    """A displacement/hard configuration small enough to build in a test."""
    args = dict(task="displacement", conditions="hard", timesteps=512, n_envs=2)
    args["env_kwargs"] = {"max_steps": 40}
    return TrainConfig(**{**args, **kw})


def test_tuned_gains_differ_from_the_papers():
    # otherwise every "tuned ≠ paper" check below would pass by accident
    assert TUNED != Gains()
    assert base_gains(tiny().env_config(), "paper") == Gains()
    assert base_gains(tiny().env_config(), "tuned") == TUNED


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        (dict(base="lqr"), "--base must be one of ('paper', 'tuned'), got 'lqr'"),
        (dict(base="tuned", mode="pure"), "--base sets the gains"),
        (dict(base="tuned", conditions="noisy"), "--base tuned: no tuned gains for"),
        (dict(zero_init="yes"), "--zero-init must be true or false"),
    ],
)
def test_bad_base_or_zero_init_is_a_value_error_naming_the_flag(kw, needle):
    with pytest.raises(ValueError, match=None) as exc:
        tiny(**kw)
    assert needle in str(exc.value)


def test_cli_names_a_condition_without_tuned_gains(tmp_path, capsys):
    from formation_rl.cli import main

    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:
        main(["--task", "distance", "--conditions", "noisy", "--base", "tuned", "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "error: --base tuned: no tuned gains for 'distance' under conditions 'noisy'" in err
    assert not out.exists()


def test_a_saved_config_without_base_loads_as_paper_without_zero_init():
    d = {k: v for k, v in tiny(base="tuned", zero_init=True).__dict__.items()}
    for key in ("base", "zero_init"):
        d.pop(key)
    cfg = TrainConfig.from_dict(json.loads(json.dumps(d)))
    assert (cfg.base, cfg.zero_init) == ("paper", False)
    assert cfg.base_gains() == Gains()


@pytest.mark.parametrize("centralised", [False, True])
def test_every_training_route_and_the_augmented_observation_use_the_tuned_law(centralised):
    from formation_rl.stagger import StaggeredStarts
    from formation_rl.trainer import action_map_of, make_base_env

    kw = dict(centralised=True, n_envs=1) if centralised else {}
    cfg = tiny(base="tuned", augment=True, **kw)
    venv = make_base_env(cfg)
    assert action_map_of(venv)[1].gains == TUNED
    if not centralised:
        assert isinstance(venv.venv, StaggeredStarts)
        assert venv.venv.controller.gains == TUNED
    env = cfg.env_config()
    obs = np.asarray(venv.reset(), dtype=float)
    obs = obs.reshape(cfg.n_envs, env.n_agents, -1)  # either route: copies × agents × block
    size = obs.shape[-1] - env.dim  # learner block [o_i, u^base_i]
    for gains, same in ((TUNED, True), (Gains(), False)):
        u = baseline_controller(env, base=gains).batch(obs[..., :size])
        assert bool(np.allclose(obs[..., size:], u, atol=1e-5)) is same


@pytest.mark.slow
def test_load_run_policy_rebuilds_the_runs_base(tmp_path, tiny_train, capsys):
    from formation_rl.policy import load_run_policy

    out = tmp_path / "tuned"
    info = tiny_train(out, "--base", "tuned", "--zero-init")
    saved = json.loads((out / "run.json").read_text())["config"]
    assert (saved["base"], saved["zero_init"]) == ("tuned", True)
    assert info["status"] == "done"
    assert load_run_policy(out).controller.gains == TUNED
    from formation_rl.cli import main

    with pytest.raises(SystemExit):
        main(["--resume", str(out), "--timesteps", "2048", "--base", "paper"])
    assert "--base 'paper' conflicts with the resumed run" in capsys.readouterr().err


@pytest.mark.parametrize("algo", ["ppo", "sac", "td3"])
@pytest.mark.parametrize(
    ("base", "mode"), [("paper", "residual"), ("tuned", "residual"), ("tuned", "passive")]
)
def test_an_untrained_zero_init_residual_is_its_base_law(algo, base, mode):
    from formation_rl.evaluation import episode_costs
    from formation_rl.policy import live_policy
    from formation_rl.tank import make_tanks
    from formation_rl.trainer import action_map_of, make_model, make_train_env

    cfg = tiny(algo=algo, base=base, mode=mode, zero_init=True, curve_episodes=3)
    venv = make_train_env(cfg)
    model = make_model(cfg, venv)
    amap, controller = action_map_of(venv)
    tanks = make_tanks(cfg.env_config(), amap)
    policy = live_policy(model, venv, amap, controller, cfg.centralised, tanks)
    learned = episode_costs(policy, cfg, 3)
    law = episode_costs(baseline_controller(cfg.env_config(), base=base), cfg, 3)
    other = episode_costs(
        baseline_controller(cfg.env_config(), base="paper" if base == "tuned" else "tuned"),
        cfg,
        3,
    )
    np.testing.assert_array_equal(learned, law)
    assert not np.allclose(learned, other)


def test_without_zero_init_the_mean_action_is_not_zero():
    from formation_rl.trainer import make_model, make_train_env

    for zero, expect in ((False, False), (True, True)):
        cfg = tiny(zero_init=zero)
        venv = make_train_env(cfg)
        model = make_model(cfg, venv)
        obs = venv.reset()
        action, _ = model.predict(obs, deterministic=True)
        assert bool(np.all(action == 0)) is expect

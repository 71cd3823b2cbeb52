"""formation_rl.algorithms: the registry, hyperparameter rules and their resolution."""

from __future__ import annotations

import pytest

from formation_rl.algorithms import (
    ALGORITHMS,
    ALGOS,
    HP_RULES,
    check_hparams,
    get_algorithm,
    resolve_hparams,
)


def test_every_registered_key_has_a_rule_and_its_default_passes_it():
    for name, entry in ALGORITHMS.items():
        for key, value in {**entry.defaults, **entry.policy_kwargs}.items():
            assert key in HP_RULES, (name, key)
            assert HP_RULES[key].accepts(value), (name, key, value)
        check_hparams(name, {**entry.defaults, **entry.policy_kwargs})


def test_registry_names_real_sb3_classes():
    sb3 = pytest.importorskip("stable_baselines3")
    from formation_rl.algorithms import algo_class

    for name in ALGOS:
        cls = algo_class(name)
        assert cls is getattr(sb3, name.upper())  # SB3's own class, no subclass
        off = hasattr(cls, "save_replay_buffer")
        assert off == get_algorithm(name).off_policy, name


@pytest.mark.parametrize(
    "algo, hp, match",
    [
        ("ppo", {"n_steps": 0}, "--hp n_steps must be an integer"),
        ("ppo", {"n_steps": 2.5}, "--hp n_steps must be an integer"),
        ("ppo", {"batch_size": 1}, "--hp batch_size"),
        ("ppo", {"gamma": "abc"}, "--hp gamma must be a number in \\(0, 1\\]"),
        ("ppo", {"gamma": 1.5}, "--hp gamma"),
        ("ppo", {"learning_rate": 0}, "--hp learning_rate"),
        ("ppo", {"clip_range": True}, "--hp clip_range"),
        ("sac", {"tau": float("nan")}, "--hp tau"),
        ("sac", {"learning_starts": -1}, "--hp learning_starts"),
        ("sac", {"net_arch": []}, "--hp net_arch"),
        ("td3", {"action_noise": -0.1}, "--hp action_noise"),
        ("td3", {"log_std_init": -1.0}, "unknown --hp keys"),
        ("sac", {"n_epochs": 3}, "unknown --hp keys"),
        ("a2c", {}, "--algo must be one of"),
    ],
)
def test_bad_hyperparameters_are_named(algo, hp, match):
    with pytest.raises(ValueError, match=match):
        check_hparams(algo, hp)


def test_resolution_fills_ppo_rollouts_and_caps_off_policy_buffers():
    hp, pk = resolve_hparams("ppo", {}, rollout_steps=400, per_step=32, timesteps=10**6)
    assert hp["n_steps"] == 400 and hp["batch_size"] == 400 * 32 // 10
    assert pk == {"net_arch": [64, 64], "log_std_init": -1.0}
    hp, _ = resolve_hparams("ppo", {"n_steps": 8}, rollout_steps=400, per_step=4, timesteps=10**6)
    assert hp["batch_size"] == 32  # at least 64, but at most the rollout (8 · 4)
    hp, _ = resolve_hparams("ppo", {}, rollout_steps=400, per_step=32, timesteps=2048)
    assert hp["n_steps"] == 64  # a small budget collects what it needs, not a whole episode
    assert hp["batch_size"] == 256  # the first divisor of 2048 at or above a tenth of it
    hp, _ = resolve_hparams("ppo", {}, rollout_steps=400, per_step=32, timesteps=1)
    assert hp["n_steps"] == 2 and hp["batch_size"] == 64  # n_steps ≥ 2; one whole rollout
    hp, pk = resolve_hparams(
        "sac", {"net_arch": [32]}, rollout_steps=400, per_step=4, timesteps=1000
    )
    assert hp["buffer_size"] == 1000 and pk == {"net_arch": [32], "log_std_init": -3.0}
    assert "net_arch" not in hp
    hp, pk = resolve_hparams("td3", {}, rollout_steps=400, per_step=4, timesteps=10**7)
    assert hp["buffer_size"] == ALGORITHMS["td3"].defaults["buffer_size"]
    assert pk == {"net_arch": [64, 64]}


def test_ppo_loads_a_model_file_with_a_subclass_option(tmp_path):
    """A model.zip written by a PPO subclass with its own constructor option (the earlier
    FastPPO's ``exact_rollouts``, which SB3's ``save`` writes into the file's data) loads as
    SB3's PPO with the same parameters."""
    pytest.importorskip("stable_baselines3")
    import zipfile

    import torch
    from stable_baselines3.common.env_util import make_vec_env

    from formation_rl.algorithms import algo_class

    ppo = algo_class("ppo")
    model = ppo("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=1), n_steps=64, device="cpu")
    model.exact_rollouts = False  # as FastPPO.__init__ set it
    model.save(tmp_path / "model.zip")
    with zipfile.ZipFile(tmp_path / "model.zip") as z:
        assert '"exact_rollouts": false' in z.read("data").decode()
    loaded = ppo.load(tmp_path / "model.zip", device="cpu")
    assert type(loaded) is ppo
    for key, value in model.policy.state_dict().items():
        assert torch.equal(value, loaded.policy.state_dict()[key]), key

"""formation_rl.ppo: FastPPO's rollout collection gives SB3's numbers bit for bit (with
``exact_rollouts``; by default SB3's with numpy's tanh in the rollout)."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

sb3 = pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from stable_baselines3.common.buffers import RolloutBuffer  # noqa: E402

from formation_envs.config import DEFAULT_COLLISION_RADIUS  # noqa: E402
from formation_rl import trainer  # noqa: E402
from formation_rl.config import TrainConfig  # noqa: E402
from formation_rl.ppo import (  # noqa: E402
    FastPPO,
    act,
    covers,
    fits,
    host_tanh,
    make_plan,
    store,
    value,
)

torch.set_num_threads(1)

BUFFER = ("observations", "actions", "rewards", "episode_starts", "values", "log_probs")
BUFFER += ("advantages", "returns")


def _config(**kw) -> TrainConfig:
    """A tiny run: 3 copies, 12-step episodes (several time-limit ends per rollout)."""
    base = {
        "task": "distance",
        "n_envs": 3,
        "timesteps": 3 * 4 * 16 * 3,
        "hparams": {"n_steps": 16, "batch_size": 48, "n_epochs": 2},
        "env_kwargs": {"max_steps": 12},
    }
    return TrainConfig(**{**base, **kw})


def _model(cls, cfg: TrainConfig, **extra):
    """A model as train.py builds it, of class ``cls``."""
    return trainer.make_model(cfg, trainer.make_train_env(cfg), cls=cls, **extra)


def _learned(cls, cfg: TrainConfig, **extra):
    model = _model(cls, cfg, **extra)
    model.learn(cfg.timesteps)
    return model


def _assert_same(fast, ref) -> None:
    for name in BUFFER:
        a, b = getattr(fast.rollout_buffer, name), getattr(ref.rollout_buffer, name)
        assert np.array_equal(a, b), name
    for (k, a), (_, b) in zip(
        fast.policy.state_dict().items(), ref.policy.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), k
    episodes = [[(e["r"], e["l"]) for e in m.ep_info_buffer] for m in (fast, ref)]  # not "t"
    assert episodes[0] == episodes[1]
    assert fast.ep_info_buffer, "the runs must finish episodes (time-limit bootstraps)"
    vf, vr = fast.get_env(), ref.get_env()
    assert np.array_equal(vf.obs_rms.mean, vr.obs_rms.mean)
    assert np.array_equal(vf.ret_rms.var, vr.ret_rms.var)


@pytest.mark.parametrize(
    "kw",
    [
        {},  # train.py's defaults: residual, staggered, per-agent rewards, "hard"
        {"stagger": False, "local_reward": 0.0},
        {"mode": "passive"},  # energy tanks in the action map
        {"mode": "pure", "conditions": None},
        {"augment": True},  # terminal observations rewritten by the wrapper
        {"centralised": True},  # DummyVecEnv + VecMonitor of the gymnasium view
    ],
)
def test_fast_collection_is_sb3s_bit_for_bit(kw):
    cfg = _config(**kw)
    fast, ref = _learned(FastPPO, cfg, exact_rollouts=True), _learned(sb3.PPO, cfg)
    assert fast.num_timesteps == ref.num_timesteps == cfg.timesteps
    _assert_same(fast, ref)


def test_collisions_end_episodes_the_same_way():
    # two agents start just outside the collision radius: terminations as well as time limits
    r = DEFAULT_COLLISION_RADIUS
    start = [[0.0, 0.0], [1.05 * r, 0.0], [1.5, 1.5], [-1.5, 1.5]]
    cfg = _config(
        mode="pure",
        hparams={"n_steps": 16, "batch_size": 48, "log_std_init": 1.0},
        env_kwargs={"max_steps": 12, "initial_positions": start},
    )
    fast, ref = _learned(FastPPO, cfg, exact_rollouts=True), _learned(sb3.PPO, cfg)
    _assert_same(fast, ref)
    lengths = [e["l"] for e in fast.ep_info_buffer]
    assert min(lengths) < 12 and max(lengths) == 12  # both ends occurred


def test_uncovered_policies_fall_back_to_sb3s_loop():
    cfg = _config()
    fast = _model(FastPPO, cfg, use_sde=True, exact_rollouts=True)
    assert not covers(fast.policy)
    fast.learn(cfg.timesteps)
    ref = _learned(sb3.PPO, cfg, use_sde=True)
    _assert_same(fast, ref)


def test_act_is_the_policys_forward():
    cfg = _config()
    model = _model(FastPPO, cfg)
    assert covers(model.policy)
    obs = torch.randn(37, model.observation_space.shape[0])
    with torch.no_grad():
        torch.manual_seed(5)
        mine = act(model.policy, obs)
        torch.manual_seed(5)
        theirs = model.policy(obs)
    for a, b in zip(mine, theirs, strict=True):
        assert torch.equal(a.reshape(b.shape), b)


def test_saved_model_is_an_sb3_ppo_file(tmp_path):
    cfg = _config()
    model = _learned(FastPPO, cfg)
    model.save(tmp_path / "model.zip")
    loaded = sb3.PPO.load(tmp_path / "model.zip", device="cpu")
    assert type(loaded) is sb3.PPO
    obs = np.random.default_rng(0).normal(size=(9, model.observation_space.shape[0]))
    a, _ = model.predict(obs.astype(np.float32), deterministic=True)
    b, _ = loaded.predict(obs.astype(np.float32), deterministic=True)
    assert np.array_equal(a, b)


class _StopAt(sb3.common.callbacks.BaseCallback):
    def __init__(self, steps: int) -> None:
        super().__init__()
        self.steps = steps

    def _on_step(self) -> bool:
        return self.num_timesteps < self.steps


def test_a_callback_stops_both_loops_at_the_same_step():
    cfg = _config()
    fast, ref = _model(FastPPO, cfg), _model(sb3.PPO, cfg)
    for model in (fast, ref):
        model.learn(cfg.timesteps, callback=_StopAt(250))
    assert 250 <= fast.num_timesteps == ref.num_timesteps < cfg.timesteps


# ------------------------------------------------------------------ act's plan, store
def _with_activation(monkeypatch, fn) -> None:
    """Every model built from a TrainConfig in this test gets activation ``fn``."""
    original = TrainConfig.hyperparameters

    def hyperparameters(self):
        hp, policy_kwargs = original(self)
        return hp, {**policy_kwargs, "activation_fn": fn}

    monkeypatch.setattr(TrainConfig, "hyperparameters", hyperparameters)


@pytest.mark.parametrize(
    ("fn", "functional"),
    [(torch.nn.Tanh, torch.tanh), (torch.nn.ReLU, torch.relu), (torch.nn.ELU, None)],
)
def test_act_runs_each_layer_as_its_module_does(monkeypatch, fn, functional):
    # tanh and relu as torch functions; an activation act does not know (ELU): the module
    _with_activation(monkeypatch, fn)
    model = _model(FastPPO, _config())
    policy = model.policy
    assert covers(policy)
    plan = make_plan(policy, 37)
    assert len(plan.pi) == len(plan.vf) == 5  # linear, activation, linear, activation, linear
    for f in plan.pi[1::2] + plan.vf[1::2]:
        assert f is functional if functional is not None else type(f) is fn
    obs = torch.randn(37, model.observation_space.shape[0]) * 3
    for mode in (torch.no_grad, torch.inference_mode):
        with mode():
            torch.manual_seed(5)
            mine = act(policy, obs, plan)
            torch.manual_seed(5)
            theirs = policy(obs)
            v = value(policy, obs, plan)
            v_sb3 = policy.predict_values(obs)
        for a, b in zip(mine, theirs, strict=True):
            assert torch.equal(a.reshape(b.shape), b)
        assert torch.equal(v, v_sb3)


def test_a_relu_policy_collects_sb3s_rollouts(monkeypatch):
    _with_activation(monkeypatch, torch.nn.ReLU)
    cfg = _config()
    _assert_same(_learned(FastPPO, cfg, exact_rollouts=True), _learned(sb3.PPO, cfg))


def test_act_rebuilds_a_plan_of_another_batch_size():
    model = _model(FastPPO, _config())
    obs = torch.randn(5, model.observation_space.shape[0])
    with torch.no_grad():
        torch.manual_seed(1)
        mine = act(model.policy, obs, make_plan(model.policy, 9))
        torch.manual_seed(1)
        theirs = model.policy(obs)
    for a, b in zip(mine, theirs, strict=True):
        assert torch.equal(a.reshape(b.shape), b)


def test_a_forward_hook_sends_collection_to_sb3s_loop():
    model = _model(FastPPO, _config())
    handle = model.policy.mlp_extractor.value_net[0].register_forward_hook(lambda m, i, o: o * 2)
    assert not covers(model.policy)
    handle.remove()
    assert covers(model.policy)


def test_store_writes_what_add_writes():
    obs_space = gymnasium.spaces.Box(-np.inf, np.inf, (5,), np.float32)
    act_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
    mine, theirs = [RolloutBuffer(3, obs_space, act_space, "cpu", n_envs=4) for _ in range(2)]
    assert fits(mine)
    rng = np.random.default_rng(0)
    for _ in range(3):
        row = (
            rng.normal(size=(4, 5)).astype(np.float32),
            rng.normal(size=(4, 2)).astype(np.float32),
            rng.normal(size=4),  # float64 rewards, cast to the buffer's float32
            rng.random(4) < 0.5,  # bool episode starts
            torch.randn(4, 1),
            torch.randn(4),
        )
        store(mine, *row)
        theirs.add(*row)
        assert mine.pos == theirs.pos and mine.full == theirs.full
    assert mine.full
    for name in BUFFER:
        a, b = getattr(mine, name), getattr(theirs, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name


class _Buffer(RolloutBuffer):
    """A subclass of SB3's buffer: FastPPO must leave it to its own ``add``."""


def test_buffers_other_than_sb3s_own_get_their_add(monkeypatch):
    cfg = _config()
    calls = []
    add = RolloutBuffer.add
    monkeypatch.setattr(RolloutBuffer, "add", lambda buf, *a: calls.append(1) or add(buf, *a))
    _learned(FastPPO, cfg)
    assert not calls  # SB3's own buffer: written by store
    fast = _learned(FastPPO, cfg, rollout_buffer_class=_Buffer, exact_rollouts=True)
    assert not fits(fast.rollout_buffer) and calls
    _assert_same(fast, _learned(sb3.PPO, cfg, rollout_buffer_class=_Buffer))


# ------------------------------------------------------------------ the default: numpy's tanh
def test_host_tanh_is_faithful_in_place():
    x = torch.cat([torch.randn(5000) * 4, torch.tensor([0.0, -0.0, 1e-30, 20.0, -20.0])])
    x = torch.cat([x, torch.tensor([float("inf"), -float("inf"), float("nan")])])
    ref = np.tanh(x.numpy().astype(np.float64))
    y = host_tanh(x)
    assert y is x
    got = y.numpy()
    assert np.isnan(got[-1]) and got[-3:-1].tolist() == [1.0, -1.0]
    ulps = np.abs(
        got[:-3].view(np.int32).astype(np.int64)
        - ref[:-3].astype(np.float32).view(np.int32).astype(np.int64)
    )
    assert ulps.max() <= 1  # within one unit in the last place of the exact value
    assert np.signbit(got[5001])  # tanh(−0) = −0


def _collect_with_host_tanh(monkeypatch) -> None:
    """SB3's own collect_rollouts with every nn.Tanh computed by host_tanh (not the update)."""
    original = sb3.PPO.collect_rollouts

    def collect(self, *args, **kwargs):
        with monkeypatch.context() as m:
            m.setattr(torch.nn.Tanh, "forward", lambda self, x: host_tanh(x.clone()))
            return original(self, *args, **kwargs)

    monkeypatch.setattr(sb3.PPO, "collect_rollouts", collect)


@pytest.mark.parametrize("kw", [{}, {"mode": "passive", "stagger": False}])
def test_default_rollouts_are_sb3s_with_numpys_tanh(monkeypatch, kw):
    """The default (exact_rollouts=False) rollout is SB3's, bit for bit, once SB3's policy
    evaluates its tanh layers by numpy during collection; the update is SB3's own."""
    cfg = _config(**kw)
    fast = _learned(FastPPO, cfg)
    assert not fast.exact_rollouts
    _collect_with_host_tanh(monkeypatch)
    _assert_same(fast, _learned(sb3.PPO, cfg))


def test_default_act_is_close_to_the_policys_forward():
    model = _model(FastPPO, _config())
    policy = model.policy
    plan = make_plan(policy, 37, exact=False)
    assert plan.pi[1] is host_tanh
    obs = torch.randn(37, model.observation_space.shape[0]) * 3
    with torch.inference_mode():
        torch.manual_seed(5)
        mine = act(policy, obs, plan)
        torch.manual_seed(5)
        theirs = policy(obs)
    for a, b in zip(mine, theirs, strict=True):
        torch.testing.assert_close(a.reshape(b.shape), b, rtol=1e-5, atol=1e-6)
    assert not torch.equal(mine[1], theirs[1].reshape(mine[1].shape))  # it is another tanh


def test_exact_rollouts_is_saved_with_the_model(tmp_path):
    model = _model(FastPPO, _config(), exact_rollouts=True)
    model.save(tmp_path / "model.zip")
    assert FastPPO.load(tmp_path / "model.zip", device="cpu").exact_rollouts
    assert not FastPPO("MlpPolicy", model.get_env(), device="cpu").exact_rollouts

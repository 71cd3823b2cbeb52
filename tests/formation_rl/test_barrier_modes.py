"""The collision barrier under learned residuals (docs/theory.md §8, §11). In passive mode each
tank is debited at least the true work of its residual, so V + ΣT = H^cl + ΣΦ + ΣT changes by
no more than the barrier baseline's sampled-data excess E_k = ΔV − ΣW, and no two agents meet,
every pair staying beyond r_min(V(0) + ΣT(0)), whatever the residual; the same adversaries do
make agents meet in plain residual mode at full scale."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from baselines.barrier import Barrier  # noqa: E402
from formation_envs.sb3 import SharedPolicyVecEnv  # noqa: E402
from formation_envs.tasks import TASKS  # noqa: E402
from formation_rl.baseline import baseline_controller  # noqa: E402
from formation_rl.config import TrainConfig  # noqa: E402
from formation_rl.wrappers import ResidualVecEnv  # noqa: E402

BARRIER = Barrier()
ADVERSARIES = ("ram", "pump", "bang-bang")
#: float32 observations: the tanks' predicted work differs from the true one by ~1e-8 J a step
TOL = 1e-6


def _actions(kind, obs, layout, rng):
    d = layout.dim
    if kind == "ram":  # full force straight at the nearest sensed agent
        r = layout.unpack_neighbours(obs)["r"][..., 0, :]
        return r / np.maximum(np.linalg.norm(r, axis=-1, keepdims=True), 1e-12)
    if kind == "pump":  # along ξ_i: injects energy
        xi = obs[..., :d]
        return xi / np.maximum(np.linalg.norm(xi, axis=-1, keepdims=True), 1e-12)
    return rng.choice([-1.0, 1.0], obs.shape[:-1] + (d,))


def run(task, mode, adversary, copies=32, steps=200, scale=4.0, seed=0):
    """(V (T+1, B), tanks (T+1, B, N), true residual work W (T, B, N), terminated (B,),
    closest distance (B,))."""
    shared = SharedPolicyVecEnv(
        task, copies, seed=seed, max_steps=10 * steps, collisions="any", neighbours="all"
    )
    venv = ResidualVecEnv(shared, mode, scale, barrier=True)
    eng = shared.engine
    cfg, lay = eng.config, eng.layout
    n = cfg.n_agents
    ctrl = baseline_controller(cfg, barrier=True)
    vstar = np.asarray(cfg.target_velocity, dtype=float)
    rng = np.random.default_rng(seed)
    obs = venv.reset().reshape(copies, n, -1)

    def energy():
        return eng.sim.hamiltonian() + BARRIER.energy(eng.sim.q)

    def tanks():
        return venv.tanks.levels.copy() if venv.tanks is not None else np.zeros((copies, n))

    V, T, W = [energy()], [tanks()], []
    ended = np.zeros(copies, dtype=bool)
    closest = np.full(copies, np.inf)
    for _ in range(steps):
        a = _actions(adversary, obs[..., : lay.size], lay, rng)
        base = ctrl.batch(eng.last_obs).astype(np.float32).astype(float)  # what u^base applies
        q0 = eng.sim.q.copy()
        flat, _, dones, infos = venv.step(a.reshape(copies * n, -1).astype(np.float32))
        share = eng.applied_force - base  # the applied force's residual share
        W.append(np.einsum("bni,bni->bn", share, eng.sim.q - q0 - vstar * cfg.dt))
        obs = flat.reshape(copies, n, -1)
        closest = np.minimum(closest, [i["min_distance"] for i in infos[::n]])
        V.append(energy())
        T.append(tanks())
        ended |= dones[::n]
        if ended.all():
            break
    return np.array(V), np.array(T), np.array(W), ended, closest


@pytest.mark.parametrize("adversary", ADVERSARIES)
@pytest.mark.parametrize("task", sorted(TASKS))
def test_passive_residual_with_the_barrier_never_collides(task, adversary):
    V, T, W, ended, closest = run(task, "passive", adversary)
    assert not ended.any(), f"copies {np.flatnonzero(ended)} collided"
    assert np.all(T >= 0)
    assert (np.diff(T, axis=0) + W).max() <= TOL  # each tank pays its residual's true work
    assert W.sum() > 0.5 or adversary == "ram"  # the adversary did push energy in
    bound = [BARRIER.min_distance(v) for v in V[0] + T[0].sum(-1)]
    assert np.all(closest >= bound)


def test_plain_residual_at_full_scale_is_not_protected():
    """The check above can fail: without tanks, a ramming residual as strong as the action
    space cancels the barrier and agents meet."""
    _, _, _, ended, closest = run("distance", "residual", "ram", scale=10.0)
    assert ended.any() and closest.min() < BARRIER.radius


def test_train_config_with_the_barrier():
    cfg = TrainConfig(task="distance", conditions=None, mode="passive", barrier=True)
    assert cfg.env_kwargs == {"collisions": "any", "neighbours": 3}
    with pytest.raises(ValueError, match="--barrier .* needs --mode residual or passive"):
        TrainConfig(task="distance", mode="pure", barrier=True)
    with pytest.raises(ValueError, match="--barrier must be true or false"):
        TrainConfig(task="distance", mode="passive", barrier="yes")


def test_every_wrapper_form_rests_on_the_barrier_law():
    """A zero residual applies exactly the barrier baseline, in the PettingZoo and gymnasium
    wrappers as in the vector one; without ``barrier=True`` it applies the plain law."""
    import gymnasium as gym

    from baselines.passivity import PassivityController
    from formation_envs import distance_v0
    from formation_rl.wrappers import ResidualGymWrapper, ResidualParallelEnv

    kw = {"collisions": "any", "neighbours": "all", "start_noise": 0.8}
    close = None
    for seed in range(50):  # a start with a pair inside the barrier's range
        probe = distance_v0.parallel_env(**kw)
        probe.reset(seed=seed)
        q = probe.unwrapped.positions
        gaps = np.linalg.norm(q[:, None] - q[None], axis=-1) + np.eye(len(q)) * 9
        if gaps.min() < 0.4:
            close = seed
            break
    assert close is not None
    for barrier in (True, False):
        inner = distance_v0.parallel_env(**kw)
        env = ResidualParallelEnv(inner, barrier=barrier)
        obs, _ = env.reset(seed=close)
        raw = inner.unwrapped.engine.last_obs.astype(float)
        want = PassivityController(inner, barrier=barrier).batch(raw)[0]
        env.step({a: np.zeros(2, np.float32) for a in env.agents})
        np.testing.assert_allclose(inner.unwrapped.engine.applied_force[0], want, atol=1e-6)
        genv = ResidualGymWrapper(gym.make("formation_envs/Distance-v0", **kw), barrier=barrier)
        genv.reset(seed=close)
        base = genv.unwrapped.engine
        want = PassivityController.from_config(base.config, barrier=barrier).batch(
            base.last_obs.astype(float)
        )[0]
        genv.step(np.zeros(genv.action_space.shape, np.float32))
        np.testing.assert_allclose(base.applied_force[0], want, atol=1e-6)

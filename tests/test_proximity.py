"""formation_envs.proximity and the env options built on it: any-pair collisions, the closest
pair in the infos, neighbour slots in the observation, each against a brute-force loop."""

from __future__ import annotations

import numpy as np
import pytest

from formation_envs.config import make_config
from formation_envs.distance_v0 import parallel_env
from formation_envs.engine import Engine
from formation_envs.errors import FormationError
from formation_envs.proximity import closest_pairs, neighbour_block
from formation_envs.vector import FormationVectorEnv


def brute_closest(q, present):
    best = (np.inf, -1, -1)
    for i in range(len(q)):
        for j in range(i + 1, len(q)):
            if present[i] and present[j]:
                r = float(np.sqrt(np.sum((q[j] - q[i]) ** 2)))
                if r < best[0]:
                    best = (r, i, j)
    return best


def brute_neighbours(q, v, k, radius, present):
    n, d = q.shape
    out = np.zeros((n, k, 1 + 2 * d))
    for i in range(n):
        if not present[i]:
            continue
        others = sorted(
            (float(np.sum((q[j] - q[i]) ** 2)), j) for j in range(n) if j != i and present[j]
        )
        for slot, (r2, j) in enumerate(others[:k]):
            if r2 <= radius**2:
                out[i, slot] = np.concatenate([[1.0], q[j] - q[i], v[j] - v[i]])
    return out


@pytest.mark.parametrize("d", [2, 3])
def test_closest_pairs_and_neighbours_match_brute_force(d):
    rng = np.random.default_rng(d)
    q, v = rng.normal(size=(20, 7, d)), rng.normal(size=(20, 7, d))
    present = rng.random((20, 7)) > 0.2
    dist, i, j = closest_pairs(q, present)
    block = neighbour_block(q, v, 4, 1.5, present)
    for b in range(20):
        ref = brute_closest(q[b], present[b])
        assert (dist[b], i[b], j[b]) == pytest.approx(ref, rel=1e-12)
        np.testing.assert_allclose(block[b], brute_neighbours(q[b], v[b], 4, 1.5, present[b]))


def test_fewer_than_two_present_agents_have_no_pair():
    dist, i, j = closest_pairs(np.zeros((1, 3, 2)), np.array([[True, False, False]]))
    assert dist[0] == np.inf and i[0] == j[0] == -1


def _unconstrained_pair(cfg):
    constrained = {tuple(sorted(p)) for p in cfg.formation.sensing_pairs.tolist()}
    n = cfg.n_agents
    return next((i, j) for i in range(n) for j in range(i + 1, n) if (i, j) not in constrained)


@pytest.mark.parametrize("rule", ["constrained", "any"])
def test_any_pair_collision_ends_the_episode_only_under_any(rule):
    env = parallel_env(collisions=rule, max_steps=200)
    cfg = env.unwrapped.config
    i, j = _unconstrained_pair(cfg)
    env.reset(seed=0)
    ended, closest = False, []
    for _ in range(200):  # pull the pair together (damped: the distance decays through r_c)
        q, v = env.unwrapped.positions, env.unwrapped.velocities
        pull = 2.0 * (q[j] - q[i])
        act = {a: np.zeros(2, dtype=np.float32) for a in env.agents}
        act[f"agent_{i}"] = (pull - 3.0 * v[i]).astype(np.float32)
        act[f"agent_{j}"] = (-pull - 3.0 * v[j]).astype(np.float32)
        _, _, term, trunc, info = env.step(act)
        closest.append(info["agent_0"])
        if term["agent_0"] or trunc["agent_0"]:
            ended = term["agent_0"]
            break
    passed = min(c["min_distance"] for c in closest)
    assert passed < cfg.collision_radius  # the pair did meet
    assert ended == (rule == "any")
    first = next(c for c in closest if c["min_distance"] < cfg.collision_radius)
    assert {first["closest_i"], first["closest_j"]} == {float(i), float(j)}


def test_neighbour_slots_in_every_form_are_the_true_relative_states():
    kw = dict(neighbours=2, sensing_radius=np.inf)
    env = parallel_env(**kw)
    obs, _ = env.reset(seed=3)
    lay = env.unwrapped.layout
    q, v = env.unwrapped.positions, env.unwrapped.velocities
    ref = brute_neighbours(q, v, 2, np.inf, np.ones(len(q), bool))
    got = np.stack([lay.unpack_neighbours(obs[f"agent_{i}"])["r"] for i in range(len(q))])
    np.testing.assert_allclose(got, ref[..., 1:3], rtol=1e-6, atol=1e-6)
    base = parallel_env()
    plain, _ = base.reset(seed=3)  # the constraint part is unchanged
    np.testing.assert_array_equal(obs["agent_1"][: lay.slots.stop], plain["agent_1"])
    venv = FormationVectorEnv("distance", 3, seed=3, **kw)
    vobs, _ = venv.reset()  # (B, N · size): copy 0 is seeded 3 like the single env
    np.testing.assert_array_equal(vobs.reshape(3, 4, lay.size)[0], np.stack(list(obs.values())))


def test_a_removed_agent_is_not_sensed():
    cfg = make_config(
        "distance", neighbours=3, sensing_radius=np.inf,
        failure={"agent": 1, "time": 0.0, "mode": "removed"},
    )  # fmt: skip
    eng = Engine(cfg, 4)
    for b in range(4):
        eng.seed(b, b)
    eng.reset()
    obs = eng.step(np.zeros((4, 4, 2))).observations
    failed = eng.perturb.failed(eng.steps)
    nb = cfg.layout.unpack_neighbours(obs)
    assert failed.any()
    assert np.all(obs[failed] == 0)
    assert np.all(failed[:, 1]) and failed.sum() == 4
    sensed = nb["mask"][..., 0].sum(axis=-1)  # (B, N): the live agents sense the 2 other live
    np.testing.assert_array_equal(sensed[:, [0, 2, 3]], 2.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"collisions": "all"}, "unknown collisions rule"),
        ({"collisions": 1}, "collisions must be"),
        ({"neighbours": 4}, r"neighbours must lie in 0\.\.3"),
        ({"neighbours": -1}, "neighbours must lie"),
        ({"neighbours": 1.0}, "neighbours must be an integer"),
        ({"neighbours": True}, "neighbours must be an integer"),
        ({"sensing_radius": 0.0}, "sensing_radius must be > 0"),
        ({"sensing_radius": float("nan")}, "sensing_radius must be > 0"),
        ({"sensing_radius": "1"}, "sensing_radius must be a number"),
    ],
)
def test_bad_proximity_options_are_named(kwargs, match):
    with pytest.raises(FormationError, match=match):
        make_config("distance", **kwargs)


def test_neighbours_all_is_every_other_agent():
    assert make_config("distance", neighbours="all").neighbours == 3

"""Formations from ``formation_envs.shapes``: large rings and triangulations (1000 agents) run
under the passivity baseline (O(N + E) kernels, errors fall, H^cl never rises), and the tasks'
``n_agents`` lattice formations are rigid, reach every env form and are met by the baseline."""

from __future__ import annotations

import importlib

import numpy as np
import pytest

from baselines import PassivityController
from formation_envs import TASK_MODULES, TASKS
from formation_envs.config import make_config
from formation_envs.errors import ConfigError, FormationError
from formation_envs.shapes import (
    LATTICE_KINDS,
    compact_lattice,
    lattice_formation,
    ring,
    triangulated,
)
from formation_envs.vector import FormationVectorEnv


def _run_baseline(formation, task: str, steps: int, **kwargs):
    venv = FormationVectorEnv(task, 1, seed=0, formation=formation, max_steps=10 * steps, **kwargs)
    ctrl = PassivityController(venv)
    obs, info = venv.reset()
    errors, energies = [info["formation_error"][0]], [info["hamiltonian"][0]]
    for _ in range(steps):
        obs, _, term, trunc, info = venv.step(
            ctrl.batch(obs.reshape(1, venv.n_agents, -1)).reshape(1, -1)
        )
        assert not (term.any() or trunc.any())
        errors.append(info["formation_error"][0])
        energies.append(info["hamiltonian"][0])
    return np.array(errors), np.array(energies)


def test_large_ring_baseline_converges_reduced():
    """A 1000-agent displacement ring from a random start: 300 steps (15 s) of the passivity
    baseline cut the worst error by 20× with H^cl non-increasing (full run: -m slow)."""
    errors, energies = _run_baseline(ring(1000), "displacement", 300)
    assert errors[-1] < errors[0] / 20
    assert np.all(np.diff(energies) <= 1e-9 * energies[0])


@pytest.mark.slow
def test_large_ring_baseline_converges():
    errors, energies = _run_baseline(ring(1000), "displacement", 1500)
    assert errors[-1] < 1e-2
    assert np.all(np.diff(energies) <= 1e-9 * energies[0])


def test_triangulated_1000_runs():
    # a random start rejects any pair closer than 4 collision radii: with ~3000 neighbour pairs
    # the default start_noise (0.3 spacings) almost never passes, so start closer to the shape
    errors, energies = _run_baseline(
        triangulated(1000, "distance"), "distance", 40, start_noise=0.1
    )
    assert errors[-1] < errors[0]
    assert np.all(np.diff(energies) <= 1e-9 * energies[0])


# ---------------------------------------------------------------- the tasks' n_agents formations
#: (task, dim) pairs the ``n_agents`` knob exists for (angles are planar).
SIZED = [(t, d) for t in TASKS for d in TASKS[t].dims]


@pytest.mark.parametrize("kind", LATTICE_KINDS)
@pytest.mark.parametrize("dim", [2, 3])
def test_lattice_formations_are_rigid_and_met_at_their_shape(kind, dim):
    if kind == "angle" and dim == 3:
        with pytest.raises(ValueError, match="2-D only"):
            lattice_formation(5, 3, "angle")
        return
    for n in [*range(3, 13), 30]:
        f = lattice_formation(n, dim, kind)
        assert (f.n_agents, f.dim) == (n, dim)
        assert f.rigidity().is_rigid, (n, f.rigidity())
        ref = f.reference_positions
        np.testing.assert_allclose(f.constraint_errors(ref)[0], 0.0, atol=1e-9)
        gaps = np.linalg.norm(ref[:, None] - ref[None], axis=-1) + 9 * np.eye(n)
        assert gaps.min() == pytest.approx(1.0)  # distinct lattice points, unit spacing
        assert len(f.constraints) <= 12 * n  # O(N) constraints


def test_compact_lattice_is_round_and_rejects_bad_sizes():
    pos = compact_lattice(7, 2)  # the centre and its hexagon of six neighbours
    np.testing.assert_allclose(np.sort(np.linalg.norm(pos - pos[0], axis=1)), [0, *[1.0] * 6])
    tet = compact_lattice(4, 3)  # a unit tetrahedron
    np.testing.assert_allclose(np.linalg.norm(tet[:, None] - tet[None], axis=-1), 1 - np.eye(4))
    for bad in (2, 3.5, True):
        with pytest.raises(ValueError, match="n_agents must be an integer"):
            compact_lattice(bad, 2)
    with pytest.raises(ValueError, match="dim must be 2 or 3"):
        compact_lattice(5, 4)


@pytest.mark.parametrize(("task", "dim"), SIZED, ids=[f"{t}-{d}d" for t, d in SIZED])
def test_paper_baseline_converges_on_the_n_agents_formation(task, dim):
    """Six agents from a random start: the paper's controller meets every constraint and v*
    without a collision within the task's default horizon."""
    env = importlib.import_module(TASK_MODULES[task]).parallel_env(n_agents=6, dim=dim)
    assert env.unwrapped.config.formation is TASKS[task].sized_formation(6, dim)
    controller = PassivityController(env)
    obs, infos = env.reset(seed=0)
    start = infos["agent_0"]["formation_error"]
    while env.agents:
        obs, _, term, _, infos = env.step(controller(obs))
    assert not any(term.values())
    assert infos["agent_0"]["formation_error"] < min(1e-2, start / 100)
    assert infos["agent_0"]["velocity_error"] < 1e-2


def test_n_agents_reaches_every_env_form():
    import gymnasium as gym

    from formation_envs.sb3 import SharedPolicyVecEnv

    n, d = 7, 3
    gym_env = gym.make("formation_envs/Distance-v0", n_agents=n, dim=d)
    assert gym_env.action_space.shape == (n * d,)
    venv = FormationVectorEnv("bearing", 2, n_agents=n, dim=d, seed=0)
    assert venv.single_action_space.shape == (n * d,)
    sb3 = SharedPolicyVecEnv("displacement", num_copies=2, n_agents=n, seed=0)
    assert sb3.num_envs == 2 * n
    made = gym.make_vec("formation_envs/Angle-v0", 2, "vector_entry_point", n_agents=n)
    assert made.unwrapped.n_agents == n


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_agents": 2}, "n_agents must be an integer ≥ 3"),
        ({"n_agents": 4.0}, "n_agents must be an integer ≥ 3"),
        ({"n_agents": 5, "dim": 4}, r"dim \(2, 3\), got dim=4"),
        ({"n_agents": 5, "preset": "paper"}, "not both"),
        ({"n_agent": 5}, "did you mean 'n_agents'"),
        ({"N": 5}, "unknown keyword argument 'N'"),
    ],
)
def test_bad_sizes_and_unknown_keywords_raise(kwargs, match):
    with pytest.raises(FormationError, match=match):
        make_config("distance", **kwargs)
    with pytest.raises(ConfigError, match="2-D only|dim \\(2,\\)"):
        make_config("angle", n_agents=5, dim=3)

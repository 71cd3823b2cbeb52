"""``formation_envs.testing``: the public env checker passes every task, preset and benchmark
condition, and names the broken property of deliberately broken envs."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import formation_envs
import formation_envs.core
from formation_envs import Distance, Formation, distance_v0
from formation_envs.conditions import BENCHMARK_CONDITIONS
from formation_envs.env import FormationParallelEnv
from formation_envs.testing import (
    CHECKS,
    PHYSICS_CHECKS,
    EnvCheckError,
    EnvCheckWarning,
    check_formation_env,
    config_kwargs,
    parametrize_envs,
)

ROOT = Path(__file__).resolve().parents[1]
SHORT = 30  # max_steps: several episodes inside the API checks


def module_of(task: str):
    return importlib.import_module(formation_envs.TASK_MODULES[task])


def readme_formation() -> Formation:
    """The README's "Custom formations" example."""
    shape = np.array([[0, 0], [1, 0], [0.5, 0.9], [1.5, 0.9]])
    return Formation.from_shape(
        shape, [Distance(0, 1), Distance(1, 2), Distance(0, 2), Distance(1, 3), Distance(2, 3)]
    )


def failed(report) -> set[str]:
    return {r.name for r in report.failures}


# ---------------------------------------------------------------------------- the suite passes
def test_every_task_and_preset_passes(task_preset):
    task, preset = task_preset
    mod = module_of(task)
    report = check_formation_env(lambda: mod.parallel_env(preset=preset, max_steps=SHORT))
    assert report.ok and {r.name for r in report.results} == set(CHECKS)
    assert not {r.name for r in report.skipped} & set(PHYSICS_CHECKS)


@pytest.mark.parametrize("conditions", sorted(BENCHMARK_CONDITIONS))
def test_every_benchmark_condition_passes(conditions):
    report = check_formation_env(
        lambda: distance_v0.parallel_env(conditions=conditions, max_steps=SHORT)
    )
    assert report.ok


@pytest.mark.parametrize(
    "kwargs",
    [
        {"neighbours": "all", "collisions": "any"},
        {"neighbours": 2, "sensing_radius": 0.8, "reward": "log"},
    ],
)
def test_proximity_and_reward_options_pass(kwargs):
    """Every option survives the checker's rebuilds (vector env, seeds) and its locality test
    (neighbour slots sense whoever is near; the constraint part stays local)."""
    report = check_formation_env(lambda: distance_v0.parallel_env(max_steps=SHORT, **kwargs))
    assert report.ok, report


def test_readme_custom_formation_passes_in_one_call():
    report = check_formation_env(lambda: distance_v0.parallel_env(formation=readme_formation()))
    assert report.ok and not report.skipped  # agents 0 and 3 share no constraint: locality runs


def test_an_env_instance_works_too():
    env = distance_v0.parallel_env(formation=readme_formation(), max_steps=SHORT)
    assert check_formation_env(env).ok


def test_config_kwargs_rebuild_the_config(task_preset):
    from formation_envs.config import make_config

    task, preset = task_preset
    cfg = module_of(task).parallel_env(preset=preset, conditions="hard").unwrapped.config
    again = make_config(task, **config_kwargs(cfg))
    for name in ("preset", "dt", "max_steps", "max_force", "conditions", "formation"):
        assert getattr(again, name) == getattr(cfg, name), name
    for name in ("target_velocity", "masses", "friction"):
        np.testing.assert_array_equal(getattr(again, name), getattr(cfg, name))


def test_example_file_passes():
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-o",
            "addopts=",
            "-q",
            "-p",
            "no:cacheprovider",
            "examples",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": str(ROOT)},
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert "2 passed" in res.stdout


# ---------------------------------------------------------------------------- broken envs fail
class WrongSignJacobian(Formation):
    """∂e/∂q with its sign flipped."""

    def jacobian(self, q):
        return -super().jacobian(q)


class LeakyEnv(FormationParallelEnv):
    """Every agent also observes the centroid of all agents: not local."""

    def _per_agent(self, obs):
        leak = np.float32(self.positions.mean())
        return {a: o + leak for a, o in super()._per_agent(obs).items()}


class UnseededEnv(FormationParallelEnv):
    """Observation noise from numpy's global RNG: not reproduced by reset(seed=)."""

    def _per_agent(self, obs):
        out = super()._per_agent(obs)
        return {
            a: o + np.random.normal(scale=1e-3, size=o.shape).astype(np.float32)  # noqa: NPY002
            for a, o in out.items()
        }


def test_wrong_jacobian_sign_is_named():
    f = WrongSignJacobian.from_shape(
        readme_formation().reference_positions, readme_formation().constraints
    )
    with pytest.raises(EnvCheckError, match=r"FAILED constraint_jacobian: .*finite difference"):
        check_formation_env(lambda: distance_v0.parallel_env(formation=f))
    report = check_formation_env(
        lambda: distance_v0.parallel_env(formation=f), raise_on_failure=False
    )
    assert failed(report) == {"constraint_jacobian"}


def test_non_local_observation_is_named():
    report = check_formation_env(
        lambda: LeakyEnv("distance", formation=readme_formation(), max_steps=SHORT),
        raise_on_failure=False,
    )
    assert "observation_locality" in failed(report)
    msg = next(r.message for r in report.failures if r.name == "observation_locality")
    assert "not local" in msg
    with pytest.raises(EnvCheckError, match="FAILED observation_locality"):
        report.raise_on_failure()


def test_unseeded_rng_is_named():
    report = check_formation_env(
        lambda: UnseededEnv("distance", max_steps=SHORT), raise_on_failure=False
    )
    assert {"determinism", "pettingzoo_seed"} <= failed(report)
    assert "RNG" in next(r.message for r in report.failures if r.name == "determinism")


def test_wrong_plant_is_named(monkeypatch):
    """A plant whose position update ignores the force held over the step (explicit Euler in
    q) instead of the exact zero-order hold."""
    sim_cls = formation_envs.core.FormationSim
    exact = sim_cls.step

    def euler_position(self, force):
        exact(self, force)
        c = self._zoh
        acc = force if c.masses is None else force / c.masses
        self.set_state(self.q - c.phi2 * acc, self.qdot)

    monkeypatch.setattr(sim_cls, "step", euler_position)
    report = check_formation_env(
        lambda: distance_v0.parallel_env(max_steps=SHORT), raise_on_failure=False
    )
    assert "zoh_matches_ode" in failed(report)
    assert "solve_ivp" in next(r.message for r in report.failures if r.name == "zoh_matches_ode")


UNSTABLE = {"preset": "paper", "dt": 1.0, "max_steps": SHORT, "max_force": 1e4}
LIBRARY_CHECKS = {"pettingzoo_parallel_api", "pettingzoo_seed", "pettingzoo_state"}


def test_rising_hamiltonian_is_named(monkeypatch):
    """At dt = 1 s the sampled-data loop is unstable: H^cl rises."""
    from baselines import PassivityController

    monkeypatch.delattr(PassivityController, "max_stable_dt", raising=False)
    report = check_formation_env(
        lambda: distance_v0.parallel_env(**UNSTABLE), raise_on_failure=False, skip=LIBRARY_CHECKS
    )
    assert failed(report) == {"hamiltonian_nonincreasing"}
    assert "H^cl rose" in report.failures[0].message


def test_dt_above_the_controllers_stable_bound_warns(monkeypatch):
    """Where the controller knows its sampled-data bound, a dt above it is a warning."""
    from baselines import PassivityController

    monkeypatch.setattr(PassivityController, "max_stable_dt", lambda self: 0.3, raising=False)
    with pytest.warns(EnvCheckWarning, match="stability bound"):
        report = check_formation_env(
            lambda: distance_v0.parallel_env(**UNSTABLE), skip=LIBRARY_CHECKS
        )
    (result,) = [r for r in report.results if r.name == "hamiltonian_nonincreasing"]
    assert result.status == "skipped" and "0.3" in result.message
    # below the bound the check runs (and passes at the default dt)
    report = check_formation_env(lambda: distance_v0.parallel_env(max_steps=SHORT))
    assert "hamiltonian_nonincreasing" not in {r.name for r in report.skipped}


def test_wrapped_and_3d_envs_pass():
    from pettingzoo.utils.wrappers import BaseParallelWrapper

    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0], [1, 1, 1.0]])
    edges = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3), (4, 1), (4, 2), (4, 3)]
    f = Formation.from_shape(pos, [Distance(i, j) for i, j in edges])
    report = check_formation_env(
        lambda: BaseParallelWrapper(distance_v0.parallel_env(formation=f, max_steps=SHORT))
    )
    assert report.ok and not report.skipped  # agents 0 and 4 share no constraint


def test_failure_message_lists_every_failed_check():
    report = check_formation_env(
        lambda: UnseededEnv("distance", formation=readme_formation(), max_steps=SHORT),
        raise_on_failure=False,
    )
    text = str(report)
    for r in report.failures:
        assert f"FAILED {r.name}: " in text
    assert text.startswith("check_formation_env(distance")


# ---------------------------------------------------------------------------- options and inputs
def test_physics_false_runs_only_the_api_checks():
    report = check_formation_env(lambda: distance_v0.parallel_env(max_steps=SHORT), physics=False)
    assert not {r.name for r in report.results} & set(PHYSICS_CHECKS)


def test_skip_marks_checks_skipped():
    report = check_formation_env(
        lambda: distance_v0.parallel_env(max_steps=SHORT), skip={"sb3_check_env"}
    )
    (res,) = [r for r in report.results if r.name == "sb3_check_env"]
    assert res.status == "skipped"


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"seeds": []}, "seeds"),
        ({"seeds": [-1]}, "seeds"),
        ({"seeds": [0, 2**32]}, r"seeds\[1\] must be an integer in \[0, 2\*\*32\)"),
        ({"seeds": [1.5]}, "seeds"),
        ({"seeds": 1.5}, "seeds"),
        ({"steps": 0}, "steps"),
        ({"steps": 2.5}, "steps"),
        ({"skip": {"no_such_check"}}, "skip.*no_such_check"),
    ],
)
def test_bad_arguments_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        check_formation_env(lambda: distance_v0.parallel_env(), **kwargs)


@pytest.mark.parametrize("bad", [42, lambda: 42])
def test_not_an_env_is_named(bad):
    with pytest.raises(TypeError, match="env_or_factory"):
        check_formation_env(bad)


def test_parametrize_envs_builds_one_case_per_factory():
    test = parametrize_envs({"a": distance_v0.parallel_env, "b": distance_v0.parallel_env})
    (mark,) = [m for m in test.pytestmark if m.name == "parametrize"]
    assert list(mark.args[1]) == ["a", "b"]
    with pytest.raises(ValueError, match="factories"):
        parametrize_envs({})
    with pytest.raises(ValueError, match="factories"):
        parametrize_envs({"a": 3})


def test_config_kwargs_rebuild_every_option():
    """The checker's rebuild keeps every field of the config, options added later included."""
    import dataclasses

    from formation_envs.config import EnvConfig, make_config
    from formation_envs.testing import config_kwargs

    cfg = make_config(
        "distance", dt=0.04, max_steps=77, collision_radius=0.03, max_force=8.0, start_noise=0.2,
        effort_weight=0.02, conditions="noisy", normalize_actions=True, reward="log",
        reward_scale=2.0, divergence_cost=500.0, collisions="any", neighbours=2,
        sensing_radius=0.7, masses=2.0, friction=0.1, target_velocity=[0.5, -0.5],
    )  # fmt: skip
    again = make_config("distance", **config_kwargs(cfg))
    for f in dataclasses.fields(EnvConfig):
        a, b = getattr(cfg, f.name), getattr(again, f.name)
        if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
            np.testing.assert_array_equal(a, b, err_msg=f.name)
        elif f.name != "formation":
            assert a == b, f.name

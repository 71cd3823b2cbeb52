"""Fixtures of the formation_rl tests: tiny training runs (rl_helpers) shared by the files."""

from __future__ import annotations

import contextlib
import io

import pytest
from rl_helpers import train_args


@pytest.fixture(scope="session")
def tiny_train():
    """``tiny_train(out, *extra, algo=, timesteps=, evaluate=)`` → the run's info dict."""
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("torch").set_num_threads(1)
    from formation_rl.cli import main

    def run(out, *extra, **kw):
        return main(train_args(out, *extra, **kw))

    return run


@pytest.fixture(scope="session")
def _ppo_run_printing(tmp_path_factory, tiny_train):
    out = tmp_path_factory.mktemp("runs") / "ppo"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        info = tiny_train(out, "--checkpoint-every", "512", evaluate=True)
    return out, info, printed.getvalue()


@pytest.fixture(scope="session")
def ppo_run(_ppo_run_printing):
    """A finished, evaluated tiny PPO run with a checkpoint at 512 steps: (dir, info)."""
    out, info, _ = _ppo_run_printing
    return out, info


@pytest.fixture(scope="session")
def ppo_run_output(_ppo_run_printing):
    """What that run printed on stdout: (dir, text)."""
    out, _, printed = _ppo_run_printing
    return out, printed

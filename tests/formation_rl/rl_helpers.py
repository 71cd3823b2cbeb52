"""Tiny training runs through the train.py CLI (imported by the formation_rl tests)."""

from __future__ import annotations

MAX_STEPS = 20  # short episodes: several ends (truncations) inside a tiny budget
TINY = [
    "--n-envs",
    "2",
    "--max-steps",
    str(MAX_STEPS),
    "--no-progress",
    "--eval-episodes",
    "2",
    "--curve-episodes",
    "2",
]
# 2 copies × 4 agents × 64 steps = 512 agent-steps per PPO rollout
HP = {
    "ppo": ["--hp", "n_steps=64", "--hp", "batch_size=256", "--hp", "n_epochs=2"],
    "sac": ["--hp", "learning_starts=128", "--hp", "batch_size=64", "--hp", "buffer_size=5000"],
    "td3": ["--hp", "learning_starts=128", "--hp", "batch_size=64", "--hp", "buffer_size=5000"],
}


def train_args(out, *extra, algo="ppo", timesteps=1024, evaluate=False) -> list[str]:
    """train.py arguments of a tiny displacement/hard run into ``out``."""
    args = [
        "--task",
        "displacement",
        "--conditions",
        "hard",
        "--algo",
        algo,
        "--timesteps",
        str(timesteps),
        "--out",
        str(out),
        *TINY,
        *HP[algo],
        *extra,
    ]
    if not evaluate:
        args.append("--no-eval")
    return args


def load_script(name: str):
    """``scripts/<name>.py`` as a module (registered in ``sys.modules`` under ``name``, so its
    dataclasses and pickles resolve)."""
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module

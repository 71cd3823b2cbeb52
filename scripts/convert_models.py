#!/usr/bin/env python
"""Convert run directories from SB3's pickled files to files that carry only numbers.

Usage (from the repository root)::

    python scripts/convert_models.py models/*              # the shipped policies
    python scripts/convert_models.py runs/my-run --keep-pickles

For every folder of a run (the run itself and each checkpoint) that holds SB3's ``model.zip``
and ``vecnormalize.pkl`` (and ``replay_buffer.pkl``), writes ``model.pt``,
``vecnormalize.json`` (and ``replay_buffer.npz``; :mod:`formation_rl.artifacts`), checks that
the policy rebuilt from the new files gives bit-identical forces and network actions to the
unpickled one on ``--observations`` observations, then removes the pickles (unless
``--keep-pickles``). Converting unpickles the old files once: run it only on files you trust
(e.g. your own runs). Exit status 2 with ``error: …`` if a folder cannot be converted or its
check fails (that folder's new files are then removed, its pickles kept).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

from formation_rl import artifacts, runs
from formation_rl.policy import load_run_policy, rebuild, run_config

LEGACY_MODEL, LEGACY_VECNORM, LEGACY_REPLAY = runs.LEGACY_FILES


def convert_folder(folder: Path, cfg, algo_cls) -> None:
    """Write the safe files of ``folder`` from its pickles (no check, nothing removed)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", artifacts.UnsafePickleWarning)
        model, vn = artifacts.load_legacy(algo_cls, folder / LEGACY_MODEL, folder / LEGACY_VECNORM)
    artifacts.save_model(model, folder / runs.MODEL_FILE, cfg.algo)
    artifacts.save_vecnormalize(vn, folder / runs.VECNORM_FILE)
    if (folder / LEGACY_REPLAY).is_file():
        model.load_replay_buffer(folder / LEGACY_REPLAY)
        artifacts.save_replay_buffer(model, folder / runs.REPLAY_FILE)


def check_folder(run: Path, folder: Path, cfg, n_obs: int) -> None:
    """ValueError unless ``folder``'s new files give the pickles' forces and actions bit for
    bit on ``n_obs`` observations."""
    from formation_envs.env import FormationParallelEnv

    info = runs.read_run(run)
    checkpoint = folder != run
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", artifacts.UnsafePickleWarning)
        old = load_run_policy(run, checkpoint=checkpoint, allow_pickle=True)
    new = load_run_policy(run, checkpoint=checkpoint)
    rng = np.random.default_rng(0)
    obs = []
    for k in range(n_obs):
        env = FormationParallelEnv(cfg.task, **info["env_args"])
        o, _ = env.reset(seed=k)
        o = np.stack([o[a] for a in env.possible_agents]).astype(float)
        obs.append(o + 0.1 * rng.standard_normal(o.shape))
    obs = np.stack(obs)
    if not np.array_equal(old.batch(obs), new.batch(obs)):
        raise ValueError(f"{folder}: the converted policy's forces differ from the pickled one's")
    x = rng.standard_normal((n_obs, *old.model.observation_space.shape)).astype(np.float32)
    a_old, _ = old.model.predict(x, deterministic=True)
    a_new, _ = new.model.predict(x, deterministic=True)
    if not np.array_equal(a_old, a_new):
        raise ValueError(f"{folder}: the converted network's actions differ from the pickled one's")
    m_old, m_new = old.vecnorm, new.vecnorm
    for key in ("obs_rms", "ret_rms"):
        for attr in ("mean", "var", "count"):
            if not np.array_equal(
                getattr(getattr(m_old, key), attr), getattr(getattr(m_new, key), attr)
            ):
                raise ValueError(f"{folder}: the converted {key}.{attr} differs")


def convert_run(run: Path, n_obs: int, keep: bool) -> list[Path]:
    """Convert every pickled folder of ``run`` (module docstring); returns them."""
    from formation_rl.algorithms import algo_class

    cfg = run_config(run, runs.read_run(run))
    folders = [run, *sorted((run / runs.CHECKPOINTS).glob("step_*"))]
    done = []
    for folder in folders:
        if not ((folder / LEGACY_MODEL).is_file() and (folder / LEGACY_VECNORM).is_file()):
            continue
        convert_folder(folder, cfg, algo_class(cfg.algo))
        try:
            if folder == run or folder == runs.latest_checkpoint(run):
                check_folder(run, folder, cfg, n_obs)
            else:  # an older checkpoint: its files at least rebuild the model
                rebuild(cfg, folder)
        except ValueError:
            for name in (runs.MODEL_FILE, runs.VECNORM_FILE, runs.REPLAY_FILE):
                (folder / name).unlink(missing_ok=True)
            raise
        done.append(folder)
    if not keep:
        for folder in done:
            for name in runs.LEGACY_FILES:
                (folder / name).unlink(missing_ok=True)
    return done


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories to convert")
    parser.add_argument(
        "--observations", type=int, default=16, help="observations of the check (default 16)"
    )
    parser.add_argument("--keep-pickles", action="store_true", help="do not remove the pickles")
    args = parser.parse_args(argv)
    if args.observations < 1:
        parser.error(f"--observations must be a positive integer, got {args.observations}")
    bad = [str(r) for r in args.runs if not runs.is_run_dir(r)]
    if bad:
        parser.error(f"not run directories (no {runs.RUN_JSON}): {bad}")
    for run in args.runs:
        try:
            done = convert_run(run, args.observations, args.keep_pickles)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"{run}: {len(done)} folder(s) converted", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Rollout collection (env side, learner side) and PPO update of train.py's model.

With one torch thread and optionally more, interleaved in one process.

A shared machine's speed drifts within minutes, so two training runs one after the other can
differ by more than the change being measured (scripts/train_benchmark.py runs whole runs in
sequence). Here every variant is a model built as ``train.py`` builds it (its defaults, the
same seed: ``stable_baselines3.PPO`` on ``VecNormalize``), and the variants take turns:
rollout r of each, then its update, for ``--rollouts`` rounds, in reverse order every other
round (so a drift favours no variant); the medians over the rounds are compared. Variants:

* ``1``: one torch thread (train.py's default);
* ``K``: K torch threads (``--threads K``).

A rollout's collection (SB3's ``collect_rollouts``) is split into the env side, the time
inside ``VecNormalize.step`` (normalisation, the action map and its baseline, the batched
env), and the learner side, the rest (the policy's forward pass, SB3's loop and its buffer).

Run:  python scripts/collection_benchmark.py [--rollouts 8] [--threads 2]
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any


def build() -> Any:
    """A model at train.py's defaults, ready to collect; its env's ``step`` accumulates its
    own wall time in ``model.env_seconds`` (a list of one float)."""
    from formation_rl import trainer
    from formation_rl.config import TrainConfig

    cfg = TrainConfig(timesteps=10**9)
    venv = trainer.make_train_env(cfg)
    model = trainer.make_model(cfg, venv)
    model._setup_learn(cfg.timesteps, None)  # resets the env (and the staggered warm-up)
    seconds = [0.0]
    step = venv.step

    def timed_step(actions: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return step(actions)
        finally:
            seconds[0] += time.perf_counter() - t0

    venv.step = timed_step  # the instance's attribute: SB3's loop calls env.step
    model.env_seconds = seconds
    return model


def measure(rollouts: int, threads: int | None) -> dict[str, Any]:
    """Median collection (env and learner side) and update seconds per variant over
    ``rollouts`` interleaved rounds."""
    import torch

    variants = {"1": (build(), 1)}
    if threads is not None and threads != 1:
        variants[str(threads)] = (build(), threads)
    parts = ("collect", "env", "learner", "update")
    times: dict[str, dict[str, list[float]]] = {k: {p: [] for p in parts} for k in variants}
    names = list(variants)
    try:
        for r in range(rollouts):
            for name in names if r % 2 == 0 else names[::-1]:  # no variant always goes first
                model, n_threads = variants[name]
                torch.set_num_threads(n_threads)
                callback = model._init_callback(None)
                model.env_seconds[0] = 0.0
                t0 = time.perf_counter()
                model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
                t1 = time.perf_counter()
                model.train()
                t = times[name]
                t["collect"].append(t1 - t0)
                t["env"].append(model.env_seconds[0])
                t["learner"].append(t1 - t0 - model.env_seconds[0])
                t["update"].append(time.perf_counter() - t1)
    finally:
        torch.set_num_threads(1)
    model = variants["1"][0]
    steps = {"vec_steps": model.n_steps, "sub_envs": model.env.num_envs}
    out = {k: {p: statistics.median(v) for p, v in t.items()} for k, t in times.items()}
    return {"steps": steps, "variants": out}


def report(res: dict[str, Any], rollouts: int) -> str:
    vec_steps, sub_envs = res["steps"]["vec_steps"], res["steps"]["sub_envs"]
    variants = res["variants"]
    ref = variants["1"]
    lines = [
        f"train.py's defaults: rollouts of {vec_steps} vec-steps × {sub_envs} sub-environments, "
        f"{rollouts} interleaved rounds, medians",
        "",
        "| torch threads | collection (s) | env side (s) | learner side (s) | "
        "per vec-step (µs) | update (s) | collection / 1 thread | update / 1 thread |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, t in variants.items():
        lines.append(
            f"| {name} | {t['collect']:.3f} | {t['env']:.3f} | {t['learner']:.3f} | "
            f"{t['collect'] / vec_steps * 1e6:.0f} | {t['update']:.3f} | "
            f"{t['collect'] / ref['collect']:.2f}× | {t['update'] / ref['update']:.2f}× |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rollouts", type=int, default=8, help="interleaved rounds (default 8)")
    p.add_argument("--threads", type=int, default=None, help="also with this many torch threads")
    args = p.parse_args(argv)
    if args.rollouts < 1 or (args.threads is not None and args.threads < 1):
        p.error("--rollouts and --threads must be positive integers")
    res = measure(args.rollouts, args.threads)
    print(report(res, args.rollouts))
    return res


if __name__ == "__main__":
    main()

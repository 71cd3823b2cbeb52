"""Rollout collection and PPO update, variant against variant, interleaved in one process.

A shared machine's speed drifts within minutes, so two training runs one after the other can
differ by more than the change being measured (scripts/train_benchmark.py runs whole runs in
sequence). Here every variant is a model built as ``train.py`` builds it (its defaults, the
same seed), and the variants take turns: rollout r of each, then its update, for
``--rollouts`` rounds, in reverse order every other round (so a drift favours no variant); the
medians over the rounds are compared. The update's arithmetic is the same for ``sb3`` and
``fast``, so their update ratio shows the measurement's own noise. Variants:

* ``sb3``: ``stable_baselines3.PPO`` itself (SB3's own ``collect_rollouts``), one torch thread;
* ``fast``: ``formation_rl.ppo.FastPPO``, train.py's learner, one torch thread;
* ``fast-exact``: ``FastPPO(exact_rollouts=True)``, the rollout's tanh layers by torch (SB3's
  numbers bit for bit) instead of numpy (``--exact``);
* ``fast-K``: ``FastPPO`` with K torch threads (``--threads K``);
* ``fast-numpy``: ``FastPPO`` with every optional numba kernel off (``--numpy``:
  ``FORMATION_ENVS_BACKEND=numpy`` for the env, the baseline and the normaliser), i.e. the
  path of an install without the ``fast`` extra; the same numbers.

Printed: per variant the median seconds of a rollout's collection and of its update, in
microseconds per vec-step (B · N agent-steps) too, and their ratio to ``sb3``; then what one
tanh layer costs by torch and by numpy (``formation_rl.ppo.host_tanh``) at a rollout's batch
(B · N × 64) and at a minibatch's (1280 × 64), the share of an update that torch's tanh layers
take at that cost (four per minibatch forward, as the two 64 × 64 networks have them), and how
the two round: over 10⁶ entries x ~ N(0, 3²), how often each equals the correctly rounded
tanh (float64's, rounded to float32), how often they differ, and their largest distance in
units in the last place.

Run:  python scripts/collection_benchmark.py [--rollouts 8] [--threads 2] [--numpy] [--exact]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import time
from typing import Any


def build(learner: str, **extra: Any) -> Any:
    """A model of ``learner`` ("sb3" or "fast") at train.py's defaults, ready to collect
    (``extra``: keyword arguments of the model's class)."""
    import stable_baselines3
    from stable_baselines3.common.vec_env import VecNormalize

    from formation_rl import trainer
    from formation_rl.config import TrainConfig
    from formation_rl.ppo import FastPPO

    cfg = TrainConfig(timesteps=10**9)
    if learner == "fast":
        venv, cls = trainer.make_train_env(cfg), FastPPO
    else:  # SB3's own PPO and VecNormalize
        venv, cls = trainer.make_train_env(cfg, VecNormalize), stable_baselines3.PPO
    model = trainer.make_model(cfg, venv, cls=cls, **extra)
    model._setup_learn(cfg.timesteps, None)  # resets the env (and the staggered warm-up)
    return model


@contextlib.contextmanager
def numpy_only(on: bool):
    """``FORMATION_ENVS_BACKEND=numpy`` inside (when ``on``): no optional numba kernel runs."""
    from formation_envs.core import BACKEND_ENV

    saved = os.environ.get(BACKEND_ENV)
    if on:
        os.environ[BACKEND_ENV] = "numpy"
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop(BACKEND_ENV, None)
        else:
            os.environ[BACKEND_ENV] = saved


def measure(
    rollouts: int, threads: int | None, numpy: bool = False, exact: bool = False
) -> dict[str, dict[str, float]]:
    """Median collection and update seconds per variant over ``rollouts`` interleaved rounds."""
    import torch

    variants = {"sb3": (build("sb3"), 1, False), "fast": (build("fast"), 1, False)}
    if exact:
        variants["fast-exact"] = (build("fast", exact_rollouts=True), 1, False)
    if threads is not None:
        variants[f"fast-{threads}"] = (build("fast"), threads, False)
    if numpy:
        with numpy_only(True):
            variants["fast-numpy"] = (build("fast"), 1, True)
    times: dict[str, dict[str, list[float]]] = {k: {"collect": [], "update": []} for k in variants}
    names = list(variants)
    for r in range(rollouts):
        for name in names if r % 2 == 0 else names[::-1]:  # no variant always goes first
            model, n_threads, numpy_path = variants[name]
            torch.set_num_threads(n_threads)
            callback = model._init_callback(None)
            with numpy_only(numpy_path):
                t0 = time.perf_counter()
                model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
                t1 = time.perf_counter()
                model.train()
            times[name]["collect"].append(t1 - t0)
            times[name]["update"].append(time.perf_counter() - t1)
    torch.set_num_threads(1)
    model = variants["fast"][0]
    steps = {
        "vec_steps": model.n_steps,
        "sub_envs": model.env.num_envs,
        "batch_size": model.batch_size,
        "n_epochs": model.n_epochs,
    }
    out = {k: {p: statistics.median(v) for p, v in t.items()} for k, t in times.items()}
    return {"steps": steps, **out}


def tanh_costs(rows: int, minibatch: int, repeats: int = 2000) -> dict[str, float]:
    """Median µs of one tanh layer (rows × 64 and minibatch × 64, float32) by torch and by
    :func:`~formation_rl.ppo.host_tanh`, and how the two round (module docstring)."""
    import numpy as np
    import torch

    from formation_rl.ppo import host_tanh

    def per_call(fn, x) -> float:
        times = []
        for _ in range(repeats if x.shape[0] <= 256 else repeats // 10):
            t0 = time.perf_counter()
            fn(x)
            times.append(time.perf_counter() - t0)
        return statistics.median(times) * 1e6

    out: dict[str, float] = {}
    gen = torch.Generator().manual_seed(0)
    with torch.inference_mode():
        for name, n in (("rollout", rows), ("minibatch", minibatch)):
            x = torch.randn(n, 64, generator=gen) * 3
            out[f"torch_{name}"] = per_call(torch.tanh, x)
            out[f"numpy_{name}"] = per_call(lambda t: host_tanh(t.clone()), x)
            out[f"clone_{name}"] = per_call(torch.clone, x)  # host_tanh's input copy here
        x = torch.randn(10**6, generator=gen) * 3
        exact = np.tanh(x.numpy().astype(np.float64)).astype(np.float32)
        t, h = torch.tanh(x).numpy(), host_tanh(x.clone()).numpy()

    def bits(a: np.ndarray) -> np.ndarray:
        return a.view(np.int32).astype(np.int64)

    out["torch_exact"] = float(np.mean(t == exact))
    out["numpy_exact"] = float(np.mean(h == exact))
    out["differ"] = float(np.mean(t != h))
    out["max_ulp"] = float(np.abs(bits(t) - bits(h)).max())
    return out


def tanh_report(tanh: dict[str, float], res: dict[str, dict[str, float]]) -> str:
    """The tanh figures, with torch's tanh layers' share of the ``fast`` variant's update."""
    steps = res["steps"]
    rollout = steps["vec_steps"] * steps["sub_envs"]
    minibatches = -(-rollout // steps["batch_size"]) * steps["n_epochs"]
    share = 4 * minibatches * tanh["torch_minibatch"] * 1e-6 / res["fast"]["update"]
    numpy = {k: tanh[f"numpy_{k}"] - tanh[f"clone_{k}"] for k in ("rollout", "minibatch")}
    return "\n".join(
        [
            f"- one tanh layer, {steps['sub_envs']} × 64 (a rollout step's): torch "
            f"{tanh['torch_rollout']:.1f} µs, numpy {numpy['rollout']:.1f} µs; "
            f"{steps['batch_size']} × 64 (a minibatch's): torch {tanh['torch_minibatch']:.0f} "
            f"µs, numpy {numpy['minibatch']:.0f} µs",
            f"- torch's tanh layers in `fast`'s update: 4 × {minibatches} minibatches × "
            f"{tanh['torch_minibatch']:.0f} µs = {share:.0%} of its median update",
            f"- rounding over 10⁶ entries x ~ N(0, 3²): torch correctly rounded on "
            f"{tanh['torch_exact']:.2%}, numpy on {tanh['numpy_exact']:.2%}; the two differ on "
            f"{tanh['differ']:.1%}, by at most {tanh['max_ulp']:.0f} unit in the last place",
        ]
    )


def report(res: dict[str, dict[str, float]], rollouts: int) -> str:
    vec_steps, sub_envs = res["steps"]["vec_steps"], res["steps"]["sub_envs"]
    ref = res["sb3"]
    lines = [
        f"train.py's defaults: rollouts of {vec_steps} vec-steps × {sub_envs} sub-environments, "
        f"{rollouts} interleaved rounds, medians",
        "",
        "| variant | collection (s) | per vec-step (µs) | update (s) | collection / sb3 | "
        "update / sb3 |",
        "|---|---|---|---|---|---|",
    ]
    for name, t in res.items():
        if name == "steps":
            continue
        lines.append(
            f"| {name} | {t['collect']:.3f} | {t['collect'] / vec_steps * 1e6:.0f} | "
            f"{t['update']:.3f} | {t['collect'] / ref['collect']:.2f}× | "
            f"{t['update'] / ref['update']:.2f}× |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rollouts", type=int, default=8, help="interleaved rounds (default 8)")
    p.add_argument("--threads", type=int, default=None, help="also FastPPO with this many")
    p.add_argument("--numpy", action="store_true", help="also FastPPO with the numba kernels off")
    p.add_argument("--exact", action="store_true", help="also FastPPO(exact_rollouts=True)")
    args = p.parse_args(argv)
    if args.rollouts < 1 or (args.threads is not None and args.threads < 1):
        p.error("--rollouts and --threads must be positive integers")
    res = measure(args.rollouts, args.threads, args.numpy, args.exact)
    steps = res["steps"]
    tanh = tanh_costs(steps["sub_envs"], steps["batch_size"])
    print(report(res, args.rollouts))
    print()
    print(tanh_report(tanh, res))
    return {**res, "tanh": tanh}


if __name__ == "__main__":
    main()

#!/usr/bin/env python
"""H^cl and the energy tanks along one episode per mode, and the measurements behind §8.

Usage::

    python scripts/tank_figure.py                 # → docs/figures/tank_episode.png
    python scripts/tank_figure.py --energy-stats  # the energy scale behind the default tank
    python scripts/tank_figure.py --excess        # the baseline's sampled-data excess E_k

The figure runs the distance task's paper example (docs/theory.md §4): the baseline alone, the
baseline plus an adversarial residual a_i = ξ_i/|ξ_i| (which pushes energy in) in
``mode="residual"``, the same adversary in ``mode="passive"`` (formation_rl.tank), and a random
residual in passive mode. The residual scale is 4 N so that the adversary overpowers the
baseline's damping. No training.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from formation_envs.engine import Engine
from formation_envs.env import FormationParallelEnv
from formation_envs.sb3 import SharedPolicyVecEnv
from formation_envs.tasks import TASKS
from formation_rl.baseline import baseline_controller
from formation_rl.wrappers import ResidualParallelEnv, ResidualVecEnv

OUT = Path(__file__).resolve().parents[1] / "docs" / "figures" / "tank_episode.png"
SCALE = 4.0  # N: the adversary's residual scale
SEED = 1_000_000


def adversary(obs: np.ndarray, d: int) -> np.ndarray:
    """a_i = ξ_i / |ξ_i|: the residual that pushes the most energy in per unit force."""
    xi = np.asarray(obs, dtype=float)[..., :d]
    return (xi / np.maximum(np.linalg.norm(xi, axis=-1, keepdims=True), 1e-12)).astype(np.float32)


def episode(mode: str | None, policy: str = "adversary", task="distance", preset="paper"):
    """(t, H^cl, tank levels (T+1, N)) of one episode of the baseline plus a residual policy
    (``"adversary"`` or ``"random"``, uniform on [−1, 1]^d, seeded); ``mode=None``: the
    baseline alone."""
    raw = FormationParallelEnv(task, preset=preset, max_steps=200)
    d, rng = raw.config.dim, np.random.default_rng(0)
    env = ResidualParallelEnv(raw, mode or "residual", SCALE)
    obs, infos = env.reset(seed=0)
    names = env.possible_agents
    H, T = [infos[names[0]]["hamiltonian"]], [[infos[a].get("tank", 0.0) for a in names]]
    while env.agents:
        if mode is None:
            act = {a: np.zeros(d, np.float32) for a in env.agents}
        elif policy == "random":
            act = {a: rng.uniform(-1, 1, d).astype(np.float32) for a in env.agents}
        else:
            act = {a: adversary(obs[a], d) for a in env.agents}
        obs, _, _, _, infos = env.step(act)
        H.append(infos[names[0]]["hamiltonian"])
        T.append([infos[a].get("tank", 0.0) for a in names])
    return raw.config.dt * np.arange(len(H)), np.array(H), np.array(T)


def figure(out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, h_base, _ = episode(None)
    _, h_res, _ = episode("residual")
    _, h_adv, t_adv = episode("passive")
    _, h_rnd, t_rnd = episode("passive", "random")
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.6), constrained_layout=True)
    ax.plot(t, h_base, color="k", lw=2.2, label="baseline alone")
    ax.plot(t, h_res, color="C3", lw=1.8, label="residual mode + adversary")
    ax.plot(t, h_adv, color="C0", lw=1.8, label="passive mode + adversary")
    stored = r"passive + adversary: $H^{cl}+\sum_i T_i$"
    ax.plot(t, h_adv + t_adv.sum(1), ":", color="C0", lw=2.2, label=stored)
    ax.plot(t, h_rnd, color="C2", lw=1.5, label="passive mode + random residual")
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("$H^{cl}$ [J] (log scale)")
    ax.set_title(f"distance task, paper example; residual scale {SCALE:g} N")
    ax.legend(fontsize=9, loc="lower left")
    ax.grid(alpha=0.3, which="both")
    for i in range(t_rnd.shape[1]):
        bx.plot(t, t_rnd[:, i], color=f"C{i}", lw=1.6, label=f"agent {i + 1}, random residual")
        bx.plot(t, t_adv[:, i], "--", color=f"C{i}", lw=1.2, label=f"agent {i + 1}, adversary")
    bx.axhline(2.0, color="grey", lw=0.8)
    bx.text(0.1, 2.0, "$T_{max}$", ha="left", va="bottom", color="grey")
    bx.set_xlabel("time [s]")
    bx.set_ylabel("tank level $T_i$ [J]")
    bx.set_title(f"passive mode: the agents' tanks ($T_0$ = {t_rnd[0, 0]:g} J)")
    bx.set_ylim(-0.05, 2.25)
    bx.legend(fontsize=8, ncol=2, loc="center right")
    bx.grid(alpha=0.3)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    print(f"wrote {out}")


def energy_stats(copies: int = 200) -> None:
    """Per task: H^cl_0 per agent at random starts and the baseline's dissipation per episode."""
    for task in TASKS:
        venv = SharedPolicyVecEnv(task, copies, seed=SEED)
        n, ctrl = venv.n_agents, baseline_controller(venv.config)
        obs = venv.reset()
        h0 = np.array([i["hamiltonian"] for i in venv.reset_infos[::n]])
        h, running = h0.copy(), np.ones(copies, dtype=bool)
        while running.any():
            force = ctrl.batch(venv.copy_view(obs)).astype(np.float32)
            obs, _, dones, infos = venv.step(force.reshape(venv.num_envs, -1))
            now = np.array([i["hamiltonian"] for i in infos[::n]])
            h = np.where(running, now, h)
            running &= ~dones[::n]
        q = np.percentile(h0 / n, [10, 50, 90])
        print(
            f"{task:14s} H^cl_0 / N [J]: p10 {q[0]:.3g}  median {q[1]:.3g}  p90 {q[2]:.3g};  "
            f"dissipated per episode / N: median {np.median((h0 - h) / n):.3g}"
        )


def excess(copies: int = 64, steps: int = 200) -> None:
    """The baseline's sampled-data excess along passive adversarial episodes (nominal plant):
    E_k = ΔH^cl_k − Σ_i W_i,k on the actual trajectory (eq. 8.2, true work from the true Δq_i)
    and E^base_k, the baseline alone from the same states; max over steps and copies, and the
    share of copies where either exceeds 1e-9 J. Paper examples, then random starts."""
    cases = [(t, p) for t in TASKS for p in TASKS[t].presets] + [(t, None) for t in TASKS]
    for task, preset in cases:
        kw = {"preset": preset} if preset else {}
        b = 1 if preset else copies
        venv = ResidualVecEnv(SharedPolicyVecEnv(task, b, seed=SEED, **kw), "passive", SCALE)
        eng, twin = venv.venv.engine, Engine(venv.venv.config, b)
        cfg = eng.config
        ctrl, n, d, v = baseline_controller(cfg), cfg.n_agents, cfg.dim, cfg.target_velocity
        obs = venv.reset()
        h = np.array([i["hamiltonian"] for i in venv.venv.reset_infos[::n]])
        e_max, eb_max = np.full(b, -np.inf), np.full(b, -np.inf)
        running = np.ones(b, dtype=bool)
        for _ in range(steps):
            q0 = eng.sim.q.copy()
            twin.sim.set_state(q0, eng.sim.qdot.copy())
            h0 = twin.sim.hamiltonian().copy()
            base = ctrl.batch(eng.last_obs).astype(np.float32).astype(float)
            twin.sim.step(base)
            eb = twin.sim.hamiltonian() - h0
            obs, _, dones, infos = venv.step(adversary(obs.reshape(b, n, -1), d).reshape(-1, d))
            work = np.einsum("bni,bni->b", eng.applied_force - base, eng.sim.q - q0 - v * cfg.dt)
            h1 = np.array([i["hamiltonian"] for i in infos[::n]])
            running &= ~dones[::n]
            e_max = np.where(running, np.maximum(e_max, h1 - h - work), e_max)
            eb_max = np.where(running, np.maximum(eb_max, eb), eb_max)
            h = h1
        label = preset or f"random × {b}"
        print(
            f"{task:14s} {label:12s} max E_k {e_max.max():10.3g} J, max E^base_k "
            f"{eb_max.max():10.3g} J; copies with E_k > 1e-9 J: {np.mean(e_max > 1e-9):.0%}, "
            f"with E^base_k > 1e-9 J: {np.mean(eb_max > 1e-9):.0%}"
        )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python scripts/tank_figure.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--out", type=Path, default=OUT, help=f"figure path (default {OUT})")
    p.add_argument("--energy-stats", action="store_true", help="print the energy scale and stop")
    p.add_argument("--excess", action="store_true", help="print E^base_k and stop")
    args = p.parse_args(argv)
    os.environ.setdefault("MPLBACKEND", "Agg")
    if args.energy_stats:
        energy_stats()
    elif args.excess:
        excess()
    else:
        figure(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

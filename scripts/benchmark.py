"""Throughput benchmark: agent-steps per second of formation_envs, its peers and a bare floor.

One run prints (and with ``--output`` writes as markdown) these tables, all measured in the same
run on the same machine:

1. single environments (N = 4): ``distance_v0.parallel_env`` (a full PettingZoo step: action
   dict in; observation, reward, termination, truncation and info dicts out; reset when done),
   MPE2 ``simple_spread`` and ``simple_formation`` (the newest version the installed mpe2
   has; PettingZoo, continuous actions), and
   the bare-numpy floor at batch 1;
2. batched (N = 4, distance task) at num_envs ∈ {1, 32, 1024, 8192}: the gymnasium
   ``FormationVectorEnv`` (full step with same-step autoreset and infos), the raw
   ``Engine.step``, the SB3 ``SharedPolicyVecEnv`` (one info dict per agent, as SB3 wants),
   VMAS ``simple_spread`` on CPU at torch's default thread count, and the floor;
3. step time of one formation against N ∈ {4, 16, 64, 256, 1024}: displacement rings and
   triangulated distance patches (``formation_envs.shapes``), with the fitted growth exponent
   p of time ∝ N^p;
4. where the time of ``Engine.step`` goes (the plant, the fused pass of infos and observations,
   the rest) and the PettingZoo dict layer on top of it;
5. the goals, met or not.

``--before REV`` also measures formation_envs as of git revision ``REV`` (extracted with
``git archive`` into a temporary folder and run by this script in a subprocess), so the report
shows before and after side by side. Rows are measured in rounds: each round times every row
once (before, ours, the peers, the floor) and the best of ``--repeats`` rounds is kept, so a
load spike on the shared machine hits the rows of one round alike.

The floor is the least a batched numpy simulator of this kind can do: damped double integrators
with 5 edge springs (graph B3 of the distance task), semi-implicit Euler, a reward, and
per-agent observations of the own velocity and the relative positions of its neighbours
(8 numbers per agent, against 56 in the distance task's observation). It runs on one core
(numpy's BLAS is limited to one thread); formation_envs uses ``--threads`` threads (default:
the cores available) for large batches; VMAS uses torch's default intra-op threads.

This version's rows run its one engine, the compiled fused pass (numba). Older versions
(``--before``) run their default backend; where they had a numpy backend beside numba, its rows
stand beside theirs, and the threads table adds numba's ``prange`` crossover.

Peers are optional (``pip install 'formation-envs[bench]'``); a missing one is reported as such.
Timing: wall clock, each row the best of ``--repeats`` rounds of ``--seconds``.

Run:  python scripts/benchmark.py --before <git revision> --output docs/benchmark.md
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # the floor's matmuls on one core

import numpy as np  # noqa: E402

from formation_envs import distance_v0  # noqa: E402
from formation_envs.config import make_config  # noqa: E402
from formation_envs.engine import Engine  # noqa: E402
from formation_envs.sb3 import SharedPolicyVecEnv  # noqa: E402
from formation_envs.shapes import ring, triangulated  # noqa: E402
from formation_envs.vector import FormationVectorEnv  # noqa: E402

BATCHES = (1, 32, 1024, 8192)
SIZES = (4, 16, 64, 256, 1024)
N_AGENTS = 4
ROOT = Path(__file__).resolve().parents[1]
#: ``--threads`` for this version's engines (None: their default).
SETTINGS: dict[str, int | None] = {"threads": None}
#: The backends this version has (``backend=`` of Engine; older versions: numpy only).
HAS_BACKENDS = "backend" in Engine.__init__.__code__.co_varnames


def _threads() -> dict[str, int]:
    """``threads=`` for the engines, when set and this version of the engine takes it."""
    if SETTINGS["threads"] is None or "threads" not in Engine.__init__.__code__.co_varnames:
        return {}
    return {"threads": SETTINGS["threads"]}


def _backend(backend: str | None) -> dict[str, str]:
    """``backend=`` for the engines (None: the version's default)."""
    return {} if backend is None or not HAS_BACKENDS else {"backend": backend}


def default_backend() -> str:
    """The backend this version's engines run by default: numba for a version whose only
    engine is compiled (it has ``formation_envs.jit``), numpy for the oldest versions."""
    if not HAS_BACKENDS:
        return "numba" if importlib.util.find_spec("formation_envs.jit") else "numpy"
    return _engine(1).sim.backend


# ------------------------------------------------------------------------------ timing
def rate(step: Callable[[], object], per_call: int, seconds: float, repeats: int = 1) -> float:
    """Best-of-``repeats`` calls per second × ``per_call`` (agent-steps per call)."""
    step()  # warm up (first calls allocate, import, fill caches)
    best = 0.0
    for _ in range(repeats):
        calls, start = 0, time.perf_counter()
        deadline = start + seconds
        while True:
            step()
            calls += 1
            now = time.perf_counter()
            if now >= deadline and calls >= 3:
                break
        best = max(best, calls * per_call / (now - start))
    return best


# ------------------------------------------------------------------------------ ours
def pettingzoo_single(backend: str | None = None) -> tuple[Callable[[], object], int]:
    """The PettingZoo env; ``backend`` through ``$FORMATION_ENVS_BACKEND`` (older versions'
    only switch)."""
    if backend is not None:
        os.environ["FORMATION_ENVS_BACKEND"] = backend
    try:
        env = distance_v0.parallel_env()
    finally:
        os.environ.pop("FORMATION_ENVS_BACKEND", None)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.possible_agents}

    def step():
        env.step(actions)
        if not env.agents:
            env.reset()

    return step, N_AGENTS


def gym_vector(
    num_envs: int, backend: str | None = None, **kwargs
) -> tuple[Callable[[], object], int]:
    kwargs = {**_threads(), **_backend(backend), **kwargs}
    venv = FormationVectorEnv("distance", num_envs, seed=0, **kwargs)
    venv.reset()
    rng = np.random.default_rng(0)
    act = rng.uniform(-1, 1, (num_envs, venv.single_action_space.shape[0]))
    return (lambda: venv.step(act)), num_envs * venv.n_agents


def _engine(num_envs: int, backend: str | None = None) -> Engine:
    cfg = make_config("distance", max_steps=10**9)
    eng = Engine(cfg, num_envs, **_threads(), **_backend(backend))
    for c in range(num_envs):
        eng.seed(c, c)
    eng.reset()
    return eng


def raw_engine(num_envs: int, backend: str | None = None) -> tuple[Callable[[], object], int]:
    eng = _engine(num_envs, backend)
    force = np.random.default_rng(0).uniform(-1, 1, (num_envs, N_AGENTS, 2))
    return (lambda: eng.step(force)), num_envs * N_AGENTS


def sb3_vector(num_envs: int) -> tuple[Callable[[], object], int]:
    venv = SharedPolicyVecEnv("distance", num_envs, seed=0, **_threads())
    venv.reset()
    act = np.random.default_rng(0).uniform(-1, 1, (venv.num_envs, 2)).astype(np.float32)
    return (lambda: venv.step(act)), venv.num_envs


def sized(kind: str, n: int) -> tuple[Callable[[], object], int]:
    if kind == "ring":
        task, formation = "displacement", ring(n, "displacement")
    else:
        task, formation = "distance", triangulated(n, "distance")
    # a smaller start_noise: the default rarely gives a start without close pairs at large N
    venv = FormationVectorEnv(
        task, 1, seed=0, formation=formation, max_steps=10**9, start_noise=0.1
    )
    venv.reset()
    act = np.zeros((1, venv.single_action_space.shape[0]))  # no drift: no collisions, no resets
    return (lambda: venv.step(act)), n


#: The timed parts of Engine.step in the breakdown (the rest is the total minus these).
PLANT, FUSED, TOTAL = "plant (exact ZOH)", "infos + observations", "Engine.step total"


def breakdown_parts(num_envs: int, backend: str | None = None) -> dict[str, Callable[[], object]]:
    """One call per part of Engine.step (distance task), from a fresh state: the plant step,
    the info quantities with the observations, and the whole step. Versions without the fused
    pass (``sim.measure``) compute ``Engine.infos`` and then the observations (which reuse the
    infos' edge quantities, as inside their step); newer ones run the fused pass first, as
    their step does."""
    eng = _engine(num_envs, backend)
    sim = eng.sim
    force = np.zeros((num_envs, N_AGENTS, 2))

    def both():
        sim.set_state(sim.q, sim.qdot)  # drops the per-state cache: measure from scratch
        if hasattr(sim, "measure"):  # as inside the step: one pass for both
            sim.measure(np.float32)
        return eng.infos(), eng.observations()

    return {PLANT: lambda: sim.step(force), FUSED: both, TOTAL: lambda: eng.step(force)}


def ours(batches: list[int], split_batches: list[int], seconds: float) -> dict[str, float]:
    """One timed run of every formation_envs row: agent-steps/s, or seconds per call for the
    breakdown (keys ``split:<num_envs>:<part>``)."""
    out: dict[str, float | str] = {"backend": default_backend()}
    out["single"] = rate(*pettingzoo_single(), seconds)
    numpy_too = HAS_BACKENDS and out["backend"] != "numpy"  # the reference beside the default
    if numpy_too:
        out["single:numpy"] = rate(*pettingzoo_single("numpy"), seconds)
    for b in batches:
        out[f"vector:{b}"] = rate(*gym_vector(b), seconds)
        out[f"engine:{b}"] = rate(*raw_engine(b), seconds)
        out[f"sb3:{b}"] = rate(*sb3_vector(b), seconds)
        if numpy_too:
            out[f"vector:numpy:{b}"] = rate(*gym_vector(b, "numpy"), seconds)
            out[f"engine:numpy:{b}"] = rate(*raw_engine(b, "numpy"), seconds)
    for b in split_batches:
        for name, fn in breakdown_parts(b).items():
            out[f"split:{b}:{name}"] = 1.0 / rate(fn, 1, seconds / 2)
        if numpy_too:
            for name, fn in breakdown_parts(b, "numpy").items():
                out[f"split:numpy:{b}:{name}"] = 1.0 / rate(fn, 1, seconds / 2)
    return out


def best_of(rounds: list[dict[str, float | None]]) -> dict[str, float | None]:
    """Per row the best round: the highest rate, or the shortest time (``split:`` rows)."""
    out: dict[str, float | None] = {}
    for k in rounds[0]:
        if isinstance(rounds[0][k], str):  # a label (the backend), the same every round
            out[k] = rounds[0][k]
            continue
        values = [r[k] for r in rounds if r.get(k) is not None]
        times = k.startswith(("split:", "wall:", "cpu:"))
        out[k] = None if not values else (min if times else max)(values)
    return out


def extract(rev: str, folder: Path) -> None:
    """formation_envs as of git revision ``rev``, into ``folder`` (``git archive``)."""
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", "--format=tar", rev, "formation_envs"],
        capture_output=True,
        check=False,
    )
    if archive.returncode != 0:
        raise SystemExit(f"--before {rev}: git archive failed: {archive.stderr.decode().strip()}")
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive.stdout, check=True)


def run_json(pythonpath: Path, flags: list[str], what: str) -> dict[str, float | None]:
    """One round of rows measured by this script in a fresh subprocess (``--ours-json`` or
    ``--peers-json``) with ``PYTHONPATH=pythonpath``: every row set starts from a clean
    process, so no row inherits another's threads (torch's OpenMP workers keep spinning after
    a VMAS step and would steal a core from the next rows on a 2-core machine)."""
    cmd = [sys.executable, str(Path(__file__).resolve()), *flags]
    env = {**os.environ, "PYTHONPATH": str(pythonpath)}
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if done.returncode != 0:
        raise SystemExit(f"{what} failed:\n{done.stderr}")
    return json.loads(done.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------ the floor
def floor(num_envs: int, dt: float = 0.05) -> tuple[Callable[[], object], int]:
    """Damped double integrators, 5 edge springs (graph B3), observations [v_i, q_j − q_i …].

    Every linear map is one small dense matmul on the flat state (B, N·d): edge vectors, spring
    forces and the observation rows, so a step is a dozen numpy calls whatever the batch.
    """
    d, n = 2, N_AGENTS
    tail = np.array([0, 1, 2, 3, 3])
    head = np.array([1, 2, 3, 0, 1])
    rest = np.sqrt(2.0) * np.array([1, 1, 1, 1, np.sqrt(2.0)])
    e = len(tail)
    inc = np.zeros((n, e))  # incidence B: +1 at the head, −1 at the tail
    inc[head, np.arange(e)], inc[tail, np.arange(e)] = 1.0, -1.0
    edge_map = np.kron(inc, np.eye(d))  # (N·d, E·d): z = q @ edge_map
    nbr = [
        [int(h if t == i else t) for t, h in zip(tail, head, strict=True) if i in (t, h)]
        for i in range(n)
    ]
    k = max(map(len, nbr))
    obs_map = np.zeros((2 * n * d, n * (d + k * d)))  # [q | v] -> per agent [v_i, q_j − q_i …]
    for i in range(n):
        col = i * (d + k * d)
        obs_map[n * d + i * d + np.arange(d), col + np.arange(d)] = 1.0
        for s, j in enumerate(nbr[i]):
            c = col + d + s * d + np.arange(d)
            obs_map[j * d + np.arange(d), c] += 1.0
            obs_map[i * d + np.arange(d), c] -= 1.0
    pair_sum = np.kron(np.eye(e), np.ones((d, 1)))  # (E·d, E): sums squares per edge
    rng = np.random.default_rng(0)
    state = {
        "x": np.concatenate([rng.normal(size=(num_envs, n * d)), np.zeros((num_envs, n * d))], 1)
    }
    u = rng.uniform(-1, 1, (num_envs, n * d))

    def step():
        x = state["x"]
        q, v = x[:, : n * d], x[:, n * d :]
        z = q @ edge_map
        length = np.sqrt((z * z) @ pair_sum)
        stretch = (length - rest) / np.maximum(length, 1e-12)
        spring = -(z * np.repeat(stretch, d, axis=1)) @ edge_map.T  # pulls back to rest length
        v = v + dt * (u + spring - v)  # unit viscous damping keeps the run bounded
        x = np.concatenate([q + dt * v, v], axis=1)
        obs = (x @ obs_map).astype(np.float32).reshape(num_envs, n, -1)
        reward = -np.sum((length - rest) ** 2, axis=1)
        state["x"] = x
        return obs, reward

    return step, num_envs * n


# ------------------------------------------------------------------------------ peers
def have(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def mpe2_name(base: str) -> str:
    """The newest ``<base>_v<k>`` module the installed mpe2 has (v3 in mpe2 1.1, v4 in 1.2)."""
    import pkgutil

    import mpe2

    found = [m.name for m in pkgutil.iter_modules(mpe2.__path__)]
    tagged = [(int(m.rsplit("_v", 1)[1]), m) for m in found if m.startswith(base + "_v")]
    if not tagged:
        raise SystemExit(f"mpe2 has no {base}_v* module (found {sorted(found)})")
    return max(tagged)[1]


def mpe2_single(name: str) -> tuple[Callable[[], object], int]:
    mod = importlib.import_module(f"mpe2.{name}")
    env = mod.parallel_env(N=N_AGENTS, continuous_actions=True)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = {
        a: rng.uniform(0, 1, env.action_space(a).shape).astype(np.float32)
        for a in env.possible_agents
    }

    def step():
        env.step({a: actions[a] for a in env.agents})
        if not env.agents:
            env.reset()

    return step, N_AGENTS


def vmas_batched(num_envs: int, threads: int | None = None) -> tuple[Callable[[], object], int]:
    """VMAS simple_spread on CPU with ``threads`` torch intra-op threads (None: its default)."""
    import torch
    import vmas

    torch.set_num_threads(TORCH_DEFAULT_THREADS[0] if threads is None else threads)

    env = vmas.make_env(
        "simple_spread",
        num_envs=num_envs,
        device="cpu",
        continuous_actions=True,
        seed=0,
        n_agents=N_AGENTS,
    )
    env.reset()
    actions = [torch.zeros((num_envs, 2)) for _ in range(N_AGENTS)]

    def step():
        with torch.no_grad():
            env.step(actions)

    return step, num_envs * N_AGENTS


def thread_rows(batches: list[int], seconds: float) -> dict[str, float]:
    """Wall and CPU seconds per FormationVectorEnv step with one thread and with the default
    thread count, the threaded pass forced on at every batch size (to find its crossover; CPU
    time counts every thread of the process)."""
    from formation_envs import core

    out = {}
    crossover = getattr(core, "THREAD_MIN_COPIES", None)  # the numpy pass's (older versions)
    backends = [] if crossover is None else [("", "numpy")]  # (key prefix, backend)
    if default_backend() == "numba":
        from formation_envs import kernels_numba

        backends.append(("numba:", "numba"))
        numba_crossover = kernels_numba.PARALLEL_MIN_COPIES
    for prefix, backend in backends:
        for b in batches:
            for label, kwargs in (("1", {"threads": 1}), ("default", {})):
                forced = 1 if label == "default" else None  # force the threaded path
                if backend == "numpy":
                    core.THREAD_MIN_COPIES = forced or crossover
                else:
                    kernels_numba.PARALLEL_MIN_COPIES = forced or numba_crossover
                step, _ = gym_vector(b, **_backend(backend), **kwargs)
                step()
                calls, wall, cpu = 0, time.perf_counter(), time.process_time()
                while calls < 3 or time.perf_counter() - wall < seconds:
                    step()
                    calls += 1
                out[f"wall:{prefix}{b}:{label}"] = (time.perf_counter() - wall) / calls
                out[f"cpu:{prefix}{b}:{label}"] = (time.process_time() - cpu) / calls
    if crossover is not None:
        core.THREAD_MIN_COPIES = crossover
    if default_backend() == "numba":
        kernels_numba.PARALLEL_MIN_COPIES = numba_crossover
    return out


#: Why a goal can be missed, read with the tables above (the page's own explanation).
SHORTFALLS = (
    "**Reading a shortfall.** On a loaded machine the threaded rows lose most: a second "
    "thread that finds no free core makes the pass slower, not faster (the threads table), "
    "and FormationVectorEnv runs the threaded pass from `PARALLEL_MIN_COPIES` copies on, so "
    "its 1024 and 8192 rows carry that loss; VMAS at its default threads loses the same way, "
    "which is why its 1-thread row is the fair peer. The numpy floor computes 8 numbers per "
    "agent and no infos, against the 56-entry observation, H^cl, the errors, both distances "
    "and the finiteness checks of every step here, and it has no Python around its step: the "
    "distance to it at small batches is the Python of `Engine.step` and the dict layer "
    '("Where the time goes"), at large ones the fused pass itself. The single env\'s '
    "ratio to MPE2 is the least stable row: the two pure-Python steps slow down differently "
    "under load, and what stands between it and the goal is the Python around the kernel "
    "(the rest of `Engine.step` and the PettingZoo dict layer, against the compiled pass)."
)

#: torch's default intra-op thread count, read before any row changes it.
TORCH_DEFAULT_THREADS: list[int] = []


def torchrl_batched(num_envs: int) -> tuple[Callable[[], object], int]:
    """The native TorchRL env (``formation_envs.torchrl``) on the same engine: a random action
    and ``step_and_maybe_reset`` per call, TorchRL's own loop (tensordicts in and out)."""
    from formation_envs.torchrl import TorchRLFormationEnv

    env = TorchRLFormationEnv("distance", num_envs, seed=0, max_steps=10**9)
    td = env.reset()

    def step():
        nonlocal td
        td = env.rand_action(td)
        _, td = env.step_and_maybe_reset(td)

    return step, num_envs * env.n_agents


def peer_rows(batches: list[int], seconds: float, peers: bool) -> dict[str, float | None]:
    """One timed run of every peer and floor row (None: the peer is skipped or missing)."""
    out: dict[str, float | None] = {}
    if peers and have("vmas") and not TORCH_DEFAULT_THREADS:
        import torch

        TORCH_DEFAULT_THREADS.append(torch.get_num_threads())
    for base in ("simple_spread", "simple_formation"):
        ok = peers and have("mpe2")
        out[f"mpe2:{base}"] = rate(*mpe2_single(mpe2_name(base)), seconds) if ok else None
    out["floor:1"] = rate(*floor(1), seconds)
    for b in batches:
        ok = peers and have("vmas")
        out[f"vmas:{b}"] = rate(*vmas_batched(b), seconds) if ok else None
        out[f"vmas1:{b}"] = rate(*vmas_batched(b, 1), seconds) if ok else None
        okt = peers and have("torchrl")
        out[f"torchrl:{b}"] = rate(*torchrl_batched(b), seconds) if okt else None
        out[f"floor:{b}"] = rate(*floor(b), seconds)
    return out


# ------------------------------------------------------------------------------ report
def fmt(x: float | None) -> str:
    if x is None:
        return "—"
    if x >= 1e6:
        return f"{x / 1e6:.2f} M"
    if x >= 1e3:
        return f"{x / 1e3:.1f} k"
    return f"{x:.0f}"


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def growth_exponent(ns: list[int], times: list[float]) -> float:
    """p of the least-squares fit log t = p log N + c."""
    return float(np.polyfit(np.log(ns), np.log(times), 1)[0])


def ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else a / b


def fx(x: float | None, unit: str = " ×") -> str:
    return "—" if x is None else f"{x:.2f}{unit}"


def main(argv: list[str] | None = None) -> str:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=1.0, help="length of one timed run")
    p.add_argument("--repeats", type=int, default=3, help="rounds of timed runs (best kept)")
    p.add_argument("--batches", type=int, nargs="+", default=list(BATCHES))
    p.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    p.add_argument("--no-peers", action="store_true", help="skip MPE2 and VMAS")
    p.add_argument("--before", metavar="REV", help="also measure formation_envs at git REV")
    p.add_argument("--threads", type=int, help="threads= of the engines (default: the cores)")
    p.add_argument("--output", type=Path, help="also write the report (markdown) here")
    p.add_argument("--ours-json", action="store_true", help=argparse.SUPPRESS)  # --before's
    p.add_argument("--split-batches", type=int, nargs="+", help=argparse.SUPPRESS)
    p.add_argument("--peers-json", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.seconds <= 0 or args.repeats < 1:
        p.error("--seconds must be > 0 and --repeats ≥ 1")
    if args.threads is not None and args.threads < 1:
        p.error("--threads must be ≥ 1")
    SETTINGS["threads"] = args.threads
    splits = args.split_batches or sorted({1, max(args.batches)})
    crossover = [b for b in args.batches if b >= 32]
    if max(args.batches) >= 8192:
        crossover = sorted({*crossover, 4096})
    if args.ours_json:  # one round of one version's rows (run_json)
        rows = ours(args.batches, splits, args.seconds)
        if crossover and "threads" in Engine.__init__.__code__.co_varnames:
            rows.update(thread_rows(crossover, args.seconds))
        print(json.dumps(rows))
        return ""
    if args.peers_json:  # one round of the peers' and the floor's rows (run_json)
        print(json.dumps(peer_rows(args.batches, args.seconds, not args.no_peers)))
        return ""

    load_before = os.getloadavg()[0]
    peers = not args.no_peers
    notes = []
    if peers and not have("mpe2"):
        notes.append("MPE2 not installed: its rows are empty (`pip install mpe2`).")
    if peers and not have("vmas"):
        notes.append("VMAS not installed: its column is empty (`pip install vmas`).")
    with tempfile.TemporaryDirectory(prefix="formation_before_") as tmp:
        if args.before:
            extract(args.before, Path(tmp))
        rounds_ours, rounds_before, rounds_peers = [], [], []
        common = ["--seconds", str(args.seconds), "--batches", *map(str, args.batches)]
        common += ["--split-batches", *map(str, splits)]
        if args.threads is not None:
            common += ["--threads", str(args.threads)]
        for _ in range(args.repeats):  # rounds: every row once per round
            versions = [(ROOT, rounds_ours, "this version")]
            if args.before:
                what = f"--before {args.before}: the old version"
                versions.append((Path(tmp), rounds_before, what))
            if len(rounds_ours) % 2:  # alternate which version goes first
                versions.reverse()
            for path, rounds, what in versions:
                rounds.append(run_json(path, ["--ours-json", *common], what))
            flags = ["--peers-json", *common] + ([] if peers else ["--no-peers"])
            rounds_peers.append(run_json(ROOT, flags, "the peers"))
    now, peer = best_of(rounds_ours), best_of(rounds_peers)
    old = best_of(rounds_before) if args.before else None
    tag = f" at `{args.before}`" if args.before else ""

    # 1. single environments
    mpe = peer["mpe2:simple_spread"]
    spread, formation = (
        (mpe2_name("simple_spread"), mpe2_name("simple_formation"))
        if peers and have("mpe2")
        else ("simple_spread", "simple_formation")
    )
    backend = now.get("backend", "numpy")
    label = "" if now.get("single:numpy") is None else f", {backend} backend"
    single = [(f"formation_envs distance_v0 (PettingZoo){label}", now["single"])]
    if now.get("single:numpy") is not None:
        single.insert(
            0, ("formation_envs distance_v0 (PettingZoo), numpy backend", now["single:numpy"])
        )
    if old is not None:
        single.insert(0, (f"formation_envs distance_v0 (PettingZoo), before{tag}", old["single"]))
    single += [
        (f"MPE2 {spread} (PettingZoo)", mpe),
        (f"MPE2 {formation} (PettingZoo)", peer["mpe2:simple_formation"]),
        ("bare numpy floor, batch 1", peer["floor:1"]),
    ]
    rows1 = [[k, fmt(v), fx(ratio(v, mpe), "")] for k, v in single]
    t1 = table(["single env (N = 4)", "agent-steps/s", "÷ MPE2 simple_spread"], rows1)

    # 2. batched
    rows2 = []
    numpy_rows = f"vector:numpy:{args.batches[0]}" in now
    for b in args.batches:
        vec, vm, fl = now[f"vector:{b}"], peer[f"vmas:{b}"], peer[f"floor:{b}"]
        row = [str(b)]
        if old is not None:
            row.append(fmt(old[f"vector:{b}"]))
        if numpy_rows:
            row += [fmt(now[f"vector:numpy:{b}"]), fmt(now[f"engine:numpy:{b}"])]
        row += [fmt(vec), fmt(now[f"engine:{b}"]), fmt(now[f"sb3:{b}"]), fmt(vm)]
        row += [fmt(peer[f"vmas1:{b}"]), fmt(peer.get(f"torchrl:{b}")), fmt(fl)]
        if old is not None:
            row.append(fx(ratio(old[f"vector:{b}"], vm), ""))
        row += [fx(ratio(vec, vm), ""), fx(ratio(vec, peer[f"vmas1:{b}"]), "")]
        row += [fx(ratio(fl, vec), "")]
        rows2.append(row)
    head2 = ["num_envs"] + (["FormationVectorEnv before"] if old is not None else [])
    if numpy_rows:
        head2 += ["FormationVectorEnv, numpy backend", "Engine.step, numpy backend"]
    head2 += [f"FormationVectorEnv, {backend}", f"Engine.step, {backend}"]
    head2 += [f"SharedPolicyVecEnv (SB3), {backend}"]
    head2 += ["VMAS simple_spread (CPU, default threads)", "VMAS, 1 thread"]
    head2 += ["TorchRLFormationEnv (native TorchRL)", "numpy floor"]
    head2 += ["before ÷ VMAS"] if old is not None else []
    head2 += ["vector ÷ VMAS", "vector ÷ VMAS 1 thread", "floor ÷ vector"]
    t2 = table(head2, rows2)

    # 2b. the threads' crossover
    t_threads = "No batch ≥ 32 measured."
    threads = _threads().get("threads") or _default_threads()
    if crossover:
        th = now
        rows_t = []
        kinds = [
            (prefix, label)
            for prefix, label in (("", "numpy (thread pool, older versions)"), ("numba:", "numba"))
            if f"wall:{prefix}{crossover[0]}:1" in th
        ]
        for prefix, label in kinds:
            for b in crossover:
                w1, wd = th[f"wall:{prefix}{b}:1"], th[f"wall:{prefix}{b}:default"]
                c1, cd = th[f"cpu:{prefix}{b}:1"], th[f"cpu:{prefix}{b}:default"]
                rows_t.append(
                    [label, str(b), f"{w1 * 1e6:.0f}", f"{wd * 1e6:.0f}", f"{w1 / wd:.2f}"]
                    + [f"{c1 * 1e6:.0f}", f"{cd * 1e6:.0f}", f"{cd / c1 - 1:+.0%}"]
                )
        t_threads = table(
            [
                "backend",
                "num_envs",
                "wall µs/step, 1 thread",
                f"wall µs/step, {threads} threads (forced)",
                "speed-up",
                "CPU µs/step, 1 thread",
                f"CPU µs/step, {threads} threads",
                "CPU overhead",
            ],
            rows_t,
        )

    # 3. scaling in N (this version only)
    rows3, step_times, fits = [], {}, {}
    for kind in ("ring", "triangulated"):
        times = [n / rate(*sized(kind, n), args.seconds, args.repeats) for n in args.sizes]
        step_times[kind] = times
        fits[kind] = growth_exponent(list(args.sizes), times)
        rows3.append([kind] + [f"{t * 1e3:.3f}" for t in times] + [f"{fits[kind]:.2f}"])
    big = [i for i, n in enumerate(args.sizes) if n >= 64]
    t3 = table(["formation"] + [f"N = {n} (ms)" for n in args.sizes] + ["exponent p"], rows3)
    if len(big) >= 2:
        tail_fit = {
            k: growth_exponent([args.sizes[i] for i in big], [t[i] for i in big])
            for k, t in step_times.items()
        }
        t3 += (
            "\n\nFitted on N ≥ 64 only (per-call overhead no longer dominates): "
            + ", ".join(f"{k} p = {v:.2f}" for k, v in tail_fit.items())
            + "."
        )
    else:
        tail_fit = fits

    # 4. where the time goes
    versions = [("before", old, "")] if old is not None else []
    if numpy_rows:
        versions.append(("after, numpy", now, "numpy:"))
    versions.append((f"after, {backend}" if numpy_rows else "after", now, ""))
    head_b, cols = ["part"], []
    for label, res, key in versions:
        for b in splits:
            head_b.append(f"{label}, num_envs = {b}" if len(versions) > 1 else f"num_envs = {b}")
            cols.append((res, b, key))

    def part(res: dict, b: int, name: str, key: str) -> float:
        def split(what: str) -> float:
            return res[f"split:{key}{b}:{what}"]

        if name == "rest":
            return max(split(TOTAL) - split(PLANT) - split(FUSED), 0.0)
        if name == "pettingzoo":
            single = res["single:numpy"] if key == "numpy:" else res["single"]
            return max(N_AGENTS / single - split(TOTAL), 0.0)
        return split(name)

    labels = {
        PLANT: PLANT,
        FUSED: "infos (H^cl, errors, distances) + observations (float32)",
        "rest": "rest of Engine.step (validation, reward, flags)",
        TOTAL: TOTAL,
        "pettingzoo": "PettingZoo dict layer on top (batch 1: env.step − Engine.step)",
    }
    rows_b = []
    for name, label in labels.items():
        row = [label]
        for res, b, key in cols:
            if name == "pettingzoo" and b != 1:
                row.append("—")
                continue
            t, total = part(res, b, name, key), res[f"split:{key}{b}:{TOTAL}"]
            row.append(f"{t * 1e6:.1f} µs ({t / total:.0%})")
        rows_b.append(row)
    t_b = table(head_b, rows_b)

    # 5. the goals, from the rows above (after: the default backend; beside it the numpy one)
    def goal(
        text: str,
        target: float,
        before: float | None,
        after: float | None,
        low: bool,
        reference: float | None = None,
        caveat: str = "",
    ) -> list[str]:
        met = None if after is None else (after <= target if low else after >= target)
        row = [text]
        if old is not None:
            row.append(fx(before))
        if numpy_rows:
            row.append(fx(reference))
        verdict = "—" if met is None else ("met" if met else "**not met**")
        row += [fx(after), verdict + (caveat if met else "")]
        return row

    def vmas_caveat(b: int) -> str:
        """A note when VMAS at its default threads ran far slower than with one (its OpenMP
        workers spinning for a core other jobs hold): then "met" is no fair result."""
        vm, vm1 = peer[f"vmas:{b}"], peer[f"vmas1:{b}"]
        if vm is None or vm1 is None or vm >= 0.5 * vm1:
            return ""
        return (
            f" (**not a fair result**: VMAS at its default threads ran {vm1 / vm:.0f} × slower "
            "than with 1 thread under this load; see the 1-thread row)"
        )

    def vec(res: dict | None, b: int, key: str = "") -> float | None:
        return None if res is None else res.get(f"vector:{key}{b}")

    goals = [
        goal(
            "single PettingZoo env ≥ 10 × MPE2 simple_spread per agent-step",
            10.0,
            ratio(old["single"], mpe) if old else None,
            ratio(now["single"], mpe),
            low=False,
            reference=ratio(now.get("single:numpy"), mpe),
        )
    ]
    for b in (1024, 8192):
        if b in args.batches:
            for vm, what in ((peer[f"vmas:{b}"], "(CPU, default threads)"),):
                goals.append(
                    goal(
                        f"FormationVectorEnv ≥ 5 × VMAS {what} at num_envs = {b}",
                        5.0,
                        ratio(vec(old, b), vm),
                        ratio(vec(now, b), vm),
                        low=False,
                        reference=ratio(vec(now, b, "numpy:"), vm),
                        caveat=vmas_caveat(b),
                    )
                )
            vm1 = peer[f"vmas1:{b}"]
            goals.append(
                goal(
                    f"(stricter) FormationVectorEnv ≥ 5 × VMAS with 1 thread at num_envs = {b}",
                    5.0,
                    ratio(vec(old, b), vm1),
                    ratio(vec(now, b), vm1),
                    low=False,
                    reference=ratio(vec(now, b, "numpy:"), vm1),
                )
            )
    if 1024 in args.batches:
        fl = peer["floor:1024"]
        goals.append(
            goal(
                "FormationVectorEnv within 2 × of the numpy floor at num_envs = 1024 "
                "(floor ÷ vector ≤ 2)",
                2.0,
                ratio(fl, vec(old, 1024)),
                ratio(fl, vec(now, 1024)),
                low=True,
                reference=ratio(fl, vec(now, 1024, "numpy:")),
            )
        )
    goals.append(
        [
            "step time no faster than linear in N (p ≤ 1, N ≥ 64)",
            *(["—"] if old is not None else []),
            *(["—"] if numpy_rows else []),
            ", ".join(f"{k}: p = {v:.2f}" for k, v in tail_fit.items()),
            "met" if all(v <= 1.0 for v in tail_fit.values()) else "**not met**",
        ]
    )
    head4 = ["goal"] + (["before"] if old is not None else [])
    head4 += ["after, numpy backend"] if numpy_rows else []
    head4 += [f"after, {backend} backend" if numpy_rows else "after", ""]
    t4 = table(head4, goals)

    load_after = os.getloadavg()[0]
    import numpy

    versions_txt = f"numpy {numpy.__version__}, Python {platform.python_version()}"
    if peers and have("vmas"):
        import torch
        import vmas

        versions_txt += (
            f", torch {torch.__version__} ({torch.get_num_threads()} intra-op threads by "
            f"default), vmas {vmas.__version__}"
        )
    if peers and have("mpe2"):
        from importlib.metadata import version

        versions_txt += f", mpe2 {version('mpe2')}"
    if have("numba"):
        from importlib.metadata import version

        versions_txt += f", numba {version('numba')}"
    machine = (
        f"{platform.machine()}, {os.cpu_count()} logical CPUs, load average "
        f"{load_before:.2f} before / {load_after:.2f} after the run; {versions_txt}; "
        f"formation_envs engines with {threads} thread(s) for large batches"
    )
    report = "\n\n".join(
        [
            "## Single environments\n\n" + t1,
            "## Batched (distance task, N = 4)\n\nagent-steps/s = num_envs × N × steps/s.\n\n" + t2,
            "## Threads (FormationVectorEnv, distance task, this version)\n\n"
            f"By default the compiled pass runs on threads from {_thread_min('numba')} copies "
            "on (below, one thread whatever `threads=` says); this table forces the threaded "
            "pass at every size to find the crossover. "
            "CPU time counts every thread; on an idle machine the wall time of the threaded "
            "pass approaches its CPU time divided by the threads, on a loaded one the second "
            "core is often not free.\n\n" + t_threads,
            "## Step time against N (one formation, FormationVectorEnv with num_envs = 1)\n\n"
            "Rings: displacement constraints (E = N); triangulated: distance constraints on a "
            "triangular lattice (E ≈ 3N).\n\n" + t3,
            "## Where the time goes (Engine.step, distance task, N = 4)\n\n"
            "Each part is timed on its own from a fresh state; the rest is the step's total "
            "minus the parts; the PettingZoo layer is the single env's step minus Engine.step "
            "at batch 1.\n\n" + t_b,
            "## Goals\n\n" + t4 + "\n\n" + SHORTFALLS,
            f"Machine: {machine}. Each number is the best of {args.repeats} rounds of "
            f"{args.seconds:g} s per row (wall clock)."
            + ("\n\n" + "\n".join(notes) if notes else ""),
        ]
    )
    print(report)
    if args.output is not None:
        command = "python scripts/benchmark.py " + " ".join(
            argv if argv is not None else sys.argv[1:]
        )
        header = (
            "# Throughput benchmark\n\n"
            "Generated by `scripts/benchmark.py` (its docstring says what each row measures); "
            "regenerate with\n\n"
            f"```\n{command.strip()}\n```\n\n"
            "Numbers depend on the machine and on what else runs on it: these were taken on a "
            "shared 2-core machine while other jobs were running (see the load average below), "
            "so compare rows of one run with each other rather than with other runs. Every row "
            "is the best of several rounds, each round timing all rows once, so the ratios "
            "compare rows measured under the same load. Each round runs every set of rows "
            "(before, this version, the peers) in a fresh process, the two versions in "
            "alternating order.\n\n"
            "**What a step computes.** Every info value (H^cl, formation error, velocity "
            "error, both distances, control effort) is read by every API form on every step, "
            "so none is skipped or moved to a slower schedule; they come from the same fused "
            "pass as the observations (`FormationSim.measure`: edge vectors, errors and "
            "ξ = q̇ − v* computed once and shared by H^cl, the errors, the distances, the "
            "observations and the reward; the observations' finiteness is checked chunk by "
            "chunk while they are in cache). Outside a step (`Engine.infos()` after a reset) "
            "the pass runs without the observations. The whole pass, and the plant's ZOH "
            "step, is one compiled call per step (`formation_envs/kernels_numba.py`), within "
            "round-off of the numpy reference (tests/oracle.py, tests/test_kernels_numba.py). "
            "Large batches run on `threads` threads (`threads=` on `Engine` and the vector "
            "envs; default numba's, `$NUMBA_NUM_THREADS`): the kernel's `prange` over slices "
            "of copies from `kernels_numba.PARALLEL_MIN_COPIES` copies on; the results are "
            "bit-identical to one thread (tests/test_core.py, tests/test_engine.py, "
            "tests/test_kernels_numba.py).\n\n"
        )
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(header + report + "\n", encoding="utf-8")
    return report


def _thread_min(backend: str = "numpy") -> int | str:
    try:
        if backend == "numba":
            from formation_envs.kernels_numba import PARALLEL_MIN_COPIES as crossover
        else:
            from formation_envs.core import THREAD_MIN_COPIES as crossover
    except ImportError:
        return "—"
    return crossover


def _default_threads() -> int:
    try:
        from formation_envs.core import default_threads
    except ImportError:  # an older version: one thread
        return 1
    return default_threads()


if __name__ == "__main__":
    main()

"""The compiled engine gives the numpy reference's numbers (tests/oracle.py) within round-off,
on every task, preset and condition bundle, on one thread and on several; without a usable
numba cache the envs still work."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys

import numpy as np
import pytest
from oracle import RTOL, NumpySim, assert_close, reference_engine
from test_engine import record_run

from formation_envs import TASKS, Bearing, Displacement, Distance, Formation
from formation_envs.conditions import BENCHMARK_CONDITIONS, Conditions, Failure
from formation_envs.config import make_config
from formation_envs.core import MEASURED_KEYS, FormationSim
from formation_envs.engine import Engine
from formation_envs.sb3 import SharedPolicyVecEnv
from formation_envs.shapes import ring, triangulated

PRESETS = [(t, p) for t in sorted(TASKS) for p in sorted(TASKS[t].presets)]


@pytest.fixture
def kernels(monkeypatch):
    """formation_envs.kernels_numba, its parallel kernel from 2 copies."""
    from formation_envs import kernels_numba

    monkeypatch.setattr(kernels_numba, "PARALLEL_MIN_COPIES", 2)
    return kernels_numba


_assert_same = assert_close


@pytest.mark.parametrize(("task", "preset"), PRESETS, ids=[f"{t}-{p}" for t, p in PRESETS])
def test_every_preset_matches_numpy(task, preset, kernels):
    """Every task × preset, 5 copies over 2 threads (the parallel kernel) and 1: observations,
    rewards, flags, infos and the state equal the numpy reference's, bit for bit, across
    autoresets (max_steps = 6)."""
    cfg = make_config(task, preset=preset, max_steps=6)
    want = record_run(reference_engine(cfg, 5, threads=1), 14, seed=3, states=True)
    for threads in (1, 2):
        got = record_run(
            Engine(
                cfg,
                5,
                threads=threads,
            ),
            14,
            seed=3,
            states=True,
        )
        _assert_same(want, got)


@pytest.mark.parametrize("conditions", sorted(BENCHMARK_CONDITIONS))
@pytest.mark.parametrize("task", sorted(TASKS))
def test_every_condition_bundle_matches_numpy(task, conditions, kernels):
    """Every task under every benchmark condition bundle (noise, delay, failures, mismatch …:
    the numba pass computes the infos there), 4 copies over 2 threads."""
    cfg = make_config(task, max_steps=5, conditions=conditions)
    want = record_run(reference_engine(cfg, 4, threads=1), 12, seed=8, states=True)
    got = record_run(
        Engine(
            cfg,
            4,
            threads=2,
        ),
        12,
        seed=8,
        states=True,
    )
    _assert_same(want, got)


def _formations():
    """Every task's default formation, large N (the sweep for the smallest distance, pairwise
    sums beyond 128 terms) and a 3-D formation of every edge type."""
    cases = [(t, make_config(t).formation) for t in sorted(TASKS)]
    cases.append(("ring40", ring(40, "displacement")))
    cases.append(("lattice150", triangulated(150)))
    pos = np.random.default_rng(3).normal(size=(5, 3))
    edges = [(0, 1), (1, 2), (2, 3), (3, 4), (4, 0), (0, 2), (1, 3)]
    types = [Distance, Displacement, Bearing, Distance, Bearing, Displacement, Distance]
    cases.append(
        ("3d", Formation.from_shape(pos, [t(*e) for t, e in zip(types, edges, strict=True)]))
    )
    return cases


@pytest.mark.parametrize(("name", "formation"), _formations(), ids=[c[0] for c in _formations()])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_fused_pass_matches_numpy(name, formation, dtype, kernels):
    """37 copies in random states with heterogeneous plants: every info and observation of
    the numba pass (1 and 3 threads) equals the numpy pass's; so does a pass without
    observations and each quantity asked for on its own."""
    bsz, n, d = 37, formation.n_agents, formation.dim
    rng = np.random.default_rng(len(name))
    q = np.asarray(formation.reference_positions) + 0.3 * rng.normal(size=(bsz, n, d))
    qdot = rng.normal(size=(bsz, n, d))

    def sim(backend: str, threads: int) -> FormationSim:
        p = np.random.default_rng(1)
        cls = NumpySim if backend == "numpy" else FormationSim
        s = cls(
            formation,
            p.uniform(0.5, 2.0, (bsz, n)),
            p.uniform(0.0, 1.0, (bsz, n)),
            p.normal(size=(bsz, d)),
            0.05,
            threads=threads,
        )
        s.set_state(q, qdot)
        return s

    ref = sim("numpy", 1)
    ref.measure(dtype)
    want_infos, want_obs = ref.infos(), ref.observations(dtype)
    for threads in (1, 3):
        fast = sim("numba", threads)
        fast.measure(dtype)
        infos, obs = fast.infos(), fast.observations(dtype)
        assert obs.dtype == want_obs.dtype
        assert_close([obs], [want_obs])
        for key in MEASURED_KEYS:
            assert_close([infos[key]], [want_infos[key]])
    alone = sim("numba", 1)  # no fused pass asked for: each quantity on its own
    assert_close([alone.hamiltonian()], [want_infos["hamiltonian"]])
    assert_close([alone.min_distance()], [want_infos["min_distance"]])
    infos_only = sim("numba", 1)
    for key, value in infos_only.infos().items():
        assert_close([value], [want_infos[key]])


def test_broken_copies_are_handled_alike(kernels):
    """A colliding copy, one whose float64 state overflows float32 observations and one whose
    step overflows to inf: the same terminations, frozen states and observations."""
    cfg = make_config("distance", max_steps=10**6)
    results = []
    for backend, threads in (("numpy", 1), ("numba", 1), ("numba", 2)):
        make = reference_engine if backend == "numpy" else Engine
        eng = make(cfg, 9, threads=threads)
        for c in range(9):
            eng.seed(c, c)
        eng.reset()
        q, qdot = eng.sim.q.copy(), eng.sim.qdot.copy()
        q[3, 1] = q[3, 0] + [0.06, 0.0]  # agents 0 and 1 share a constraint: collide
        qdot[3, 1] = qdot[3, 0] + [-0.3, 0.0]
        qdot[7, 2, 0] = 1e39  # finite in float64, not in float32
        qdot[5, 0, 1] = 1.7e308  # the step overflows to inf
        eng.sim.set_state(q, qdot)
        res = eng.step(np.zeros((9, cfg.n_agents, cfg.dim)))
        results.append([res.observations, res.rewards, res.terminated, res.truncated])
        results[-1] += [res.infos[k] for k in sorted(res.infos)] + [eng.sim.q, eng.sim.qdot]
    assert results[0][2].tolist() == [i in (3, 5, 7) for i in range(9)]
    _assert_same(results[0], results[1])
    _assert_same(results[0], results[2])


def test_codes_are_the_registry_positions():
    """The step's error of a type is the type's own compiled formula, found by its registry
    position: a one-row table per type gives the type's error_kernel."""
    from formation_envs.constraints import KINDS, REGISTRY
    from formation_envs.constraints.dispatch import slot_errors

    rng = np.random.default_rng(3)
    r1, r2, target = rng.normal(size=(3, 1, len(KINDS), 2))
    got = slot_errors(np.arange(len(KINDS)), np.ones(len(KINDS), bool), target, r1, r2)
    for code, spec in enumerate(REGISTRY.values()):
        r1c, r2c, tc = ((*x[0, code], 0.0) for x in (r1, r2, target))
        want = spec.error_kernel(r1c, r2c, tc, True, 2)
        assert tuple(got[0, code]) == want[:2], spec.kind


def test_engine_pickles(kernels):
    """An engine survives pickling (its kernel plan is plain arrays)."""
    eng = Engine(make_config("distance"), 2)
    eng.reset()
    copy = pickle.loads(pickle.dumps(eng))
    force = np.zeros((2, 4, 2))
    np.testing.assert_array_equal(copy.step(force).observations, eng.step(force).observations)


_STEP = (
    "import numpy as np\n"
    "from formation_envs import distance_v0\n"
    "env = distance_v0.parallel_env()\n"
    "env.reset(seed=0)\n"
    "env.step({a: np.zeros(2, np.float32) for a in env.agents})\n"
    "print('stepped')\n"
)


def test_unwritable_numba_cache_warns_and_works(tmp_path):
    """No writable cache location (numba's locators all declining, as for a read-only install
    with a read-only HOME and NUMBA_CACHE_DIR): a CacheWarning, an announced compile and a
    working env, instead of numba's "no locator available" at import."""
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    env = {
        **os.environ,
        "HOME": str(ro),
        "NUMBA_CACHE_DIR": str(ro),
        "NUMBA_CACHE_LOCATOR_CLASSES": "IPythonCacheLocator,ZipCacheLocator",
    }
    done = subprocess.run(
        [sys.executable, "-c", _STEP], capture_output=True, text=True, env=env, timeout=600
    )
    assert done.returncode == 0, done.stderr
    assert "stepped" in done.stdout
    assert "CacheWarning: numba cannot write its cache" in done.stderr
    assert done.stderr.count("compiling the numba kernels") == 1
    assert "no locator available" not in done.stderr


def test_warm_cache_is_silent():
    """A process that finds every kernel it runs in the cache prints nothing (the first
    run, which may compile, announces it once)."""
    runs = [
        subprocess.run([sys.executable, "-c", _STEP], capture_output=True, text=True, timeout=600)
        for _ in range(2)
    ]
    assert all(r.returncode == 0 for r in runs), runs[0].stderr
    assert runs[0].stderr.count("compiling the numba kernels") <= 1
    assert runs[1].stderr == ""


FAILURE_MODES = ["inert", "removed"]


@pytest.mark.parametrize("mode", FAILURE_MODES)
@pytest.mark.parametrize(("name", "formation"), _formations(), ids=[c[0] for c in _formations()])
def test_condition_kernels_are_bit_identical(name, formation, mode, kernels):
    """The conditions' compiled actuators, observations and failure-aware infos
    (formation_envs.perturbations_numba): noise, delay, norm or box saturation, wind and a
    failure that either stays in the formation or is removed from it, on every formation of
    test_fused_pass_matches_numpy (3-D, large N, pairwise sums over many constraints)."""
    from formation_envs.conditions import Conditions, Failure

    cond = Conditions(
        force_limit=2.0,
        force_limit_kind="box" if mode == "removed" else "norm",  # both saturations
        obs_noise_std=0.05,
        wind=(0.3,) + (0.0,) * (formation.dim - 1),
        gust_std=0.2,
        delay_steps=2,
        failure=Failure(agent=None, time=None, mode=mode),
    )
    task = name if name in TASKS else "heterogeneous"  # any mix of types
    cfg = make_config(task, formation=formation, max_steps=6, conditions=cond)
    want = record_run(reference_engine(cfg, 5, threads=1), 14, seed=4, states=True)
    got = record_run(
        Engine(
            cfg,
            5,
            threads=1,
        ),
        14,
        seed=4,
        states=True,
    )
    _assert_same(want, got)


@pytest.mark.parametrize("kind", ["norm", "box"])
@pytest.mark.parametrize("dim", [2, 3])
def test_compiled_actuators_equal_saturate(kind, dim, kernels):
    """perturbations_numba.actuate = perturbations.saturate, then the failed agents zeroed:
    forces inside, outside and exactly on the bound (|u| = L, u_c = ±L), zero forces."""
    from formation_envs import perturbations_numba
    from formation_envs.perturbations import saturate

    rng = np.random.default_rng(dim)
    force = rng.normal(size=(40, 5, dim)) * 10 ** rng.uniform(-3, 1, size=(40, 5, 1))
    limit = 2.0
    force[0, 0] = 0.0
    force[1, 0, 0] = limit  # on the box bound
    force[2, 1, :] = -limit
    force[3, 2] = limit * np.eye(dim)[0]  # |u| = L
    failed = rng.random((40, 5)) < 0.2
    want, want_sat = saturate(force, limit, kind)
    want = np.where(failed[..., None], 0.0, want)
    got, got_sat = perturbations_numba.actuate(force, limit, kind == "norm", True, failed)
    assert got.tobytes() == want.tobytes()
    np.testing.assert_array_equal(got_sat, want_sat & ~failed)


@pytest.mark.parametrize(
    ("task", "formation"),
    [(t, None) for t in sorted(TASKS)] + [("distance", triangulated(5))],  # N = 4, 5
)
def test_agent_rewards_match_the_numpy_reference_engine(task, formation, kernels):
    """SharedPolicyVecEnv's per-agent rewards (local_reward β = 0.7, formation_envs.cost_shares)
    on the compiled engine equal those on the numpy reference engine under "hard" (failures,
    frozen costs) across autoresets, as do its observations."""
    out = {}
    for backend in ("numpy", "numba"):
        kw = {} if formation is None else {"formation": formation}
        env = SharedPolicyVecEnv(
            task, 4, seed=2, local_reward=0.7, conditions="hard", max_steps=9, **kw
        )
        if backend == "numpy":
            env.engine = reference_engine(env.config, 4)
        rng = np.random.default_rng(0)
        rows = [env.reset()]
        for _ in range(20):
            env.step_async(rng.uniform(-1, 1, (env.num_envs, env.config.dim)).astype(np.float32))
            obs, rewards, dones, _ = env.step_wait()
            rows += [obs, rewards, dones]
        out[backend] = rows
    _assert_same(out["numpy"], out["numba"])
    first = out["numba"][2].reshape(4, -1)  # the first step's rewards, per copy and agent
    assert (first.max(axis=1) > first.min(axis=1)).all()  # the agents' shares differ


def _broken(q: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``q`` with non-finite and degenerate copies: NaN, ±inf, positions whose squares and
    products overflow (1e200), all agents at one point (zero edges: bearings and angles at the
    TINY floor), two agents together."""
    q = q.copy()
    n, d = q.shape[1:]
    q[0, 0] = np.nan
    q[1, 1, 0] = np.inf
    q[2, 0, d - 1] = -np.inf
    q[3] = 1e200 * rng.normal(size=(n, d))
    q[4] = 0.0
    q[5, 1] = q[5, 0]
    return q


@pytest.mark.parametrize(("name", "formation"), _formations(), ids=[c[0] for c in _formations()])
def test_fused_pass_constraint_errors_match_numpy(name, formation, kernels):
    """|e| per constraint from the numba fused pass (FormationSim.constraint_errors: no numpy
    recomputation) equals Formation.constraint_errors, byte for byte in 2-D (NaN payloads
    included) and within round-off in 3-D (the same non-finite entries): every task, 3-D,
    large N; random, non-finite and degenerate states; 1 and 3 threads; a pass with or without
    observations; read-only, computed once."""
    bsz, n, d = 23, formation.n_agents, formation.dim
    rng = np.random.default_rng(len(name))
    q = np.asarray(formation.reference_positions) + 0.3 * rng.normal(size=(bsz, n, d))
    q = _broken(q, rng)
    with np.errstate(all="ignore"):
        want = formation.constraint_errors(q)
    assert want.shape == (bsz, len(formation.constraints))
    assert np.isnan(want).any()  # (and ±inf for the types whose errors overflow)
    for threads, obs_dtype in ((1, None), (1, np.float32), (3, None), (3, np.float64)):
        sim = FormationSim(
            formation, np.ones((bsz, n)), np.zeros((bsz, n)), np.zeros((bsz, d)), 0.05,
            threads=threads,
        )  # fmt: skip
        sim.set_state(q, rng.normal(size=(bsz, n, d)))
        if obs_dtype is not None:
            sim.measure(obs_dtype)
        got = sim.constraint_errors()
        assert got.dtype == want.dtype, (threads, obs_dtype)
        if d == 2:
            assert got.tobytes() == want.tobytes(), (threads, obs_dtype)
        else:
            np.testing.assert_allclose(got, want, rtol=RTOL, err_msg=f"{threads} {obs_dtype}")
        assert not got.flags.writeable
        assert sim.constraint_errors() is got  # once per state
        sim.set_state(q[::-1], np.zeros((bsz, n, d)))  # a new state: a new pass
        with np.errstate(all="ignore"):
            np.testing.assert_allclose(
                sim.constraint_errors(), formation.constraint_errors(q[::-1]), rtol=RTOL
            )


def _failure_engines(task, formation, cond, bsz=6, seed=5):
    """A numpy and a numba Engine of one configuration, reset alike, in the same random
    state."""
    cfg = make_config(task, formation=formation, max_steps=50, conditions=cond)
    engines = [reference_engine(cfg, bsz, threads=1), Engine(cfg, bsz, threads=1)]
    rng = np.random.default_rng(seed)
    n, d = cfg.n_agents, cfg.dim
    q = np.asarray(cfg.formation.reference_positions) + 0.2 * rng.normal(size=(bsz, n, d))
    qdot = rng.normal(size=(bsz, n, d))
    sat = rng.random((bsz, n)) < 0.4
    for eng in engines:
        for c in range(bsz):
            eng.seed(seed + c, c)
        eng.reset()
        eng.sim.set_state(q, qdot)
        eng.saturated = sat.copy()
    return engines


def _assert_infos_same(want: dict, got: dict) -> None:
    assert list(want) == list(got)
    for key in want:
        assert_close([np.asarray(want[key])], [np.asarray(got[key])])


@pytest.mark.parametrize("mode", FAILURE_MODES)
@pytest.mark.parametrize(
    ("task", "formation"),
    [(t, None) for t in sorted(TASKS)] + [("heterogeneous", c[1]) for c in _formations()[5:]],
    ids=[*sorted(TASKS), *(c[0] for c in _formations()[5:])],
)
def test_compiled_failure_infos_before_and_after_the_failure_step(task, formation, mode, kernels):
    """The numba backend's per-step condition infos (perturbations_numba.step_infos: the
    failed agents, active constraints, failed_agent, saturation and the failure-aware H^cl,
    errors and distances in one call) equal the numpy path's byte for byte when no copy, some
    copies (one exactly at its failure step k_f, one at k_f − 1) and every copy has failed;
    failed() and active() then return what the kernel found, and the observations that use
    them equal the numpy path's."""
    cond = Conditions(
        force_limit=2.0, obs_noise_std=0.05, failure=Failure(agent=None, time=None, mode=mode)
    )
    engines = _failure_engines(task, formation, cond)
    bsz, n = engines[0].num_envs, engines[0].config.n_agents
    fail_agent = np.arange(bsz) % n
    fail_step = np.array([3, 4, 5, 5, 6, 10])
    for eng in engines:
        eng.perturb.fail_agent[:] = fail_agent
        eng.perturb.fail_step[:] = fail_step
    for k in (0, 4, 5, 9, 10, 12):  # none; copies 0, 1; 0 … 3 (2, 3 at k_f); 0 … 4; all
        infos, obs, failed = [], [], []
        for eng in engines:
            eng.steps[:] = k
            eng.sim.set_state(eng.sim.q, eng.sim.qdot)  # a new state: a new fused pass
            infos.append(eng.infos(np.arange(bsz, dtype=float)))
            obs.append(eng.perturb.observe(eng.sim, eng.steps, np.float32))
            failed.append(eng.perturb.failed(eng.steps))
        _assert_infos_same(*infos)
        np.testing.assert_array_equal(
            infos[1]["failed_agent"], np.where(k >= fail_step, fail_agent, -1)
        )
        assert_close([obs[0]], [obs[1]])
        expect = (np.arange(n) == fail_agent[:, None]) & (k >= fail_step)[:, None]
        for f in failed:
            np.testing.assert_array_equal(f, expect)
            assert not f.flags.writeable
        pert = engines[1].perturb
        np.testing.assert_array_equal(pert.active(failed[1]), engines[0].perturb.active(failed[0]))
    # a failure step written after the infos: failed() sees it (its cache key has it)
    engines[1].perturb.fail_step[:] = 0
    assert engines[1].perturb.failed(engines[1].steps).sum() == bsz


@pytest.mark.parametrize(
    "cond",
    [
        Conditions(force_limit=2.0),  # saturation alone: no failure keys
        Conditions(failure=Failure(agent=1, time=0.0, mode="removed")),  # failure alone
        Conditions(force_limit=1.0, force_limit_kind="box", failure=Failure(agent=0, time=0.2)),
    ],
    ids=["saturation", "failure", "both"],
)
def test_compiled_condition_infos_of_one_condition(cond, kernels):
    """step_infos with only one of saturation and failure on, at several steps: the same
    keys and bytes as the numpy path's."""
    engines = _failure_engines("distance", None, cond, bsz=4)
    for k in (0, 3, 8):
        infos = []
        for eng in engines:
            eng.steps[:] = k
            eng.sim.set_state(eng.sim.q, eng.sim.qdot)
            infos.append(eng.infos())
        _assert_infos_same(*infos)
        assert ("saturation" in infos[1]) == cond.saturates
        assert ("failed_agent" in infos[1]) == cond.fails


@pytest.mark.parametrize(
    "cond",
    [
        Conditions(wind=(0.3, -0.1), gust_std=0.2, delay_steps=2, obs_noise_std=0.05),
        Conditions(wind=(0.3, 0.0)),  # a constant disturbance, no gust draws
        Conditions(gust_std=0.4, gust_tau=0.3),  # gusts, no wind, no noise
        Conditions(delay_steps=1),  # the delay buffer alone
        Conditions(obs_noise_std=0.1),  # draws for the noise only
    ],
    ids=["all", "wind", "gusts", "delay", "noise"],
)
def test_compiled_advance_equals_numpy(cond, kernels):
    """perturbations_numba.advance (the OU gusts g ← a g + b n, the disturbance w + g and
    the delay buffer push) leaves the gusts, the disturbance and the delay buffers as the
    numpy path does, byte for byte, step after step; the gusts and the disturbance are new
    arrays each step (as numpy makes them), never written in place."""
    engines = _failure_engines("distance", None, cond, bsz=5)
    rng = np.random.default_rng(0)
    for _ in range(7):
        force = rng.uniform(-3, 3, (5, 4, 2))
        old = [(e.perturb.gust, e.perturb.disturbance) for e in engines]
        olds = [(g.copy(), w.copy()) for g, w in old]
        for eng in engines:
            eng.step(force)
        a, b = (e.perturb for e in engines)
        assert a.gust.tobytes() == b.gust.tobytes()
        assert a.disturbance.tobytes() == b.disturbance.tobytes()
        assert a._q_hist.tobytes() == b._q_hist.tobytes() and a._head == b._head
        assert a._v_hist.tobytes() == b._v_hist.tobytes()
        assert a._noise.tobytes() == b._noise.tobytes()
        g, w = old[1]
        assert g.tobytes() == olds[1][0].tobytes() and w.tobytes() == olds[1][1].tobytes()

"""Property-based fuzzing of the command lines and of run directories (issue 27).

The property: whatever the arguments or the state of a run directory, ``train.py``,
``python -m baselines.evaluate``, ``python -m baselines.reproduce`` and
``scripts/rl_benchmark.py`` end either cleanly or with ``error: …`` and exit status 2 — never a
traceback — and a refused command leaves the disk as it was. The argument fuzzers stop each
command once its arguments are accepted (the work itself is what the other tests run); the
run-directory fuzzers run evaluations and resumes to the end on damaged copies of real runs.
"""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import tempfile
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")
pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from rl_helpers import load_script  # noqa: E402

import baselines.evaluate as ev  # noqa: E402
from baselines import reproduce  # noqa: E402
from formation_rl import runs  # noqa: E402
from formation_rl.cli import main as train_main  # noqa: E402
from formation_rl.policy import load_run_policy  # noqa: E402

MODELS = Path(__file__).resolve().parents[2] / "models"
SHIPPED = MODELS / "distance-hard-residual-seed0"
OTHER = MODELS / "bearing-hard-pure-seed0"
EVAL = ["--task", "distance", "--conditions", "hard", "--episodes", "1", "--max-steps", "3"]

FAST = settings(
    max_examples=40,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning", "ignore::RuntimeWarning")


class Accepted(Exception):
    """Raised by a stub in place of the work: the arguments were accepted."""


def _accepted(*args, **kwargs):
    raise Accepted


def _snapshot(root: Path) -> list[tuple[str, int]]:
    return sorted((str(p.relative_to(root)), p.stat().st_size) for p in root.rglob("*"))


def check_cli(main, argv: list[str], root: Path) -> str:
    """``main(argv)``: accepted, finished, or ``error: …`` with status 2 and the disk under
    ``root`` unchanged; anything else (an exception, another status) fails the test."""
    before = _snapshot(root)
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            main(argv)
        except Accepted:
            return "accepted"
        except SystemExit as exc:
            if exc.code in (0, None):
                return "exit 0"
            text = err.getvalue()
            assert exc.code == 2, (argv, exc.code, text)
            assert "error: " in text and "Traceback" not in text, (argv, text)
            assert _snapshot(root) == before, argv
            return "refused"
    return "finished"


@contextlib.contextmanager
def workspace():
    """A scratch folder with a file in it (for paths under a file) and a real run copy."""
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        (root / "afile").write_text("x")
        shutil.copytree(SHIPPED, root / "run")
        yield root


# ------------------------------------------------------------------ argument values
NUMBERS = st.one_of(
    st.integers(-3, 5).map(str),
    st.sampled_from(["0", "-1", "1e9", "nan", "inf", "-inf", "1.5", "abc", "", "9" * 30]),
)
PATHS = st.sampled_from(["new", "afile", "afile/sub", "run", "new/deeper", "", "."])
TEXT = st.one_of(
    st.sampled_from(["distance", "bearing", "all", "hard", "nominal", "none", "x", "", "../x"]),
    st.text(max_size=6),
)


def _argv(draw, flags: dict[str, st.SearchStrategy], root: Path) -> list[str]:
    chosen = draw(st.lists(st.sampled_from(sorted(flags)), max_size=5, unique=True))
    argv: list[str] = []
    for flag in chosen:
        strategy = flags[flag]
        if strategy is None:
            argv.append(flag)
            continue
        value = draw(strategy)
        if strategy is PATHS:
            value = str(root / value) if value else value
        argv += [flag, value]
    return argv


TRAIN_FLAGS = {
    "--task": TEXT,
    "--conditions": TEXT,
    "--algo": st.sampled_from(["ppo", "sac", "td3", "dqn"]),
    "--mode": st.sampled_from(["residual", "pure", "passive", "x"]),
    "--timesteps": NUMBERS,
    "--seed": NUMBERS,
    "--n-envs": NUMBERS,
    "--out": PATHS,
    "--resume": PATHS,
    "--overwrite": None,
    "--centralised": None,
    "--augment": None,
    "--residual-scale": NUMBERS,
    "--tank-capacity": NUMBERS,
    "--tank-initial": NUMBERS,
    "--reward-clip": NUMBERS,
    "--local-reward": NUMBERS,
    "--checkpoint-every": NUMBERS,
    "--eval-episodes": NUMBERS,
    "--curve-episodes": NUMBERS,
    "--hp": st.sampled_from(["gamma=0.9", "gamma=abc", "n_stepz=3", "x", "batch_size=-1"]),
    "--max-steps": NUMBERS,
    "--torch-threads": NUMBERS,
    "--stop-after": NUMBERS,
}


@FAST
@given(data=st.data())
def test_train_arguments_are_accepted_or_refused_cleanly(data, monkeypatch):
    monkeypatch.setattr("formation_rl.trainer.run", _accepted)
    with workspace() as root:
        argv = _argv(data.draw, TRAIN_FLAGS, root)
        if "--out" not in argv and "--resume" not in argv:
            argv += ["--out", str(root / "default-out")]
        check_cli(train_main, [*argv, "--no-progress"], root)


EVAL_FLAGS = {
    "--task": TEXT,
    "--preset": st.sampled_from(["random", "paper", "paper_line", "x"]),
    "--episodes": NUMBERS,
    "--seed": NUMBERS,
    "--conditions": TEXT,
    "--dt": NUMBERS,
    "--out": PATHS,
    "--render": st.sampled_from(["ep.gif", "afile/ep.gif", "ep.txt", "run"]),
    "--policy": st.sampled_from(["baseline", "run", "afile", "x", "."]),
    "--unsafe-pickle": None,
}


@FAST
@given(data=st.data())
def test_evaluate_arguments_are_accepted_or_refused_cleanly(data, monkeypatch):
    monkeypatch.setattr(ev, "_run", _accepted)
    with workspace() as root:
        argv = _argv(data.draw, EVAL_FLAGS, root)
        argv = [str(root / a) if a in ("ep.gif", "afile/ep.gif", "ep.txt") else a for a in argv]
        argv = [str(root / a) if a in ("run", "afile") else a for a in argv]
        check_cli(ev.main, [*argv, "--max-steps", "3", "--no-progress"], root)


REPRODUCE_FLAGS = {
    "--out": PATHS,
    "--docs-dir": PATHS,
    "--dt": NUMBERS,
    "--horizon-scale": NUMBERS,
    "--checks": None,
    "--docs": None,
}


@FAST
@given(data=st.data())
def test_reproduce_arguments_are_accepted_or_refused_cleanly(data, monkeypatch):
    monkeypatch.setattr(reproduce, "_run", _accepted)
    with workspace() as root:
        argv = _argv(data.draw, REPRODUCE_FLAGS, root)
        if "--out" not in argv:
            argv += ["--out", str(root / "results")]
        if "--docs-dir" not in argv:
            argv += ["--docs-dir", str(root / "docs")]
        check_cli(reproduce.main, [*argv, "--no-progress"], root)


BENCH_FLAGS = {
    "--tasks": TEXT,
    "--conditions": TEXT,
    "--modes": st.sampled_from(["residual", "pure", "passive", "x"]),
    "--seeds": NUMBERS,
    "--timesteps": NUMBERS,
    "--n-envs": NUMBERS,
    "--episodes": NUMBERS,
    "--max-steps": NUMBERS,
    "--hp": st.sampled_from(["gamma=0.9", "gamma=abc", "x"]),
    "--runs": PATHS,
    "--export-models": PATHS,
    "--reuse": None,
    "--allow-missing": None,
}


@FAST
@given(data=st.data())
def test_rl_benchmark_arguments_are_accepted_or_refused_cleanly(data, monkeypatch):
    bench = load_script("rl_benchmark")
    monkeypatch.setattr(bench, "_main", _accepted)
    with workspace() as root:
        argv = _argv(data.draw, BENCH_FLAGS, root)
        if "--runs" not in argv:
            argv += ["--runs", str(root / "runs")]
        check_cli(bench.main, [*argv, "--doc", str(root / "docs" / "page.md")], root)


# ------------------------------------------------------------------ damaged run directories
def _json_paths(value, prefix=()):
    """Every key path of a JSON document."""
    if isinstance(value, dict):
        for k, v in value.items():
            yield (*prefix, k)
            yield from _json_paths(v, (*prefix, k))


JSON_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**40), 2**40),
    st.floats(allow_nan=False),
    st.text(max_size=8),
    st.lists(st.integers(-3, 3), max_size=3),
    st.just({}),
)


@st.composite
def damages(draw, files: list[str]):
    """A list of operations on a run directory's files."""
    ops = []
    for _ in range(draw(st.integers(1, 3))):
        name = draw(st.sampled_from(files))
        kind = draw(st.sampled_from(["truncate", "garbage", "delete", "json", "swap"]))
        if kind == "truncate":
            ops.append((kind, name, draw(st.floats(0, 0.99))))
        elif kind == "garbage":
            ops.append((kind, name, draw(st.binary(max_size=64))))
        elif kind == "json":
            ops.append((kind, name, draw(st.integers(0, 200)), draw(JSON_VALUES)))
        else:
            ops.append((kind, name))
    return ops


def apply(run: Path, ops, other: Path) -> None:
    for op in ops:
        kind, name = op[0], op[1]
        path = run / name
        if not path.is_file():
            continue
        if kind == "truncate":
            data = path.read_bytes()
            path.write_bytes(data[: int(len(data) * op[2])])
        elif kind == "garbage":
            path.write_bytes(op[2])
        elif kind == "delete":
            path.unlink()
        elif kind == "swap" and (other / name).is_file():
            shutil.copy(other / name, path)
        elif kind == "json":
            try:
                doc = json.loads(path.read_text())
            except (UnicodeDecodeError, json.JSONDecodeError):
                continue
            keys = list(_json_paths(doc))
            if not keys:
                continue
            *parents, last = keys[op[2] % len(keys)]
            node = doc
            for k in parents:
                node = node[k]
            node[last] = op[3]
            path.write_text(json.dumps(doc))


@FAST
@given(ops=damages([runs.RUN_JSON, runs.MODEL_FILE, runs.VECNORM_FILE]))
def test_a_damaged_shipped_policy_evaluates_or_is_refused_cleanly(ops):
    with workspace() as root:
        run = root / "run"
        apply(run, ops, OTHER)
        try:
            load_run_policy(run)
        except ValueError:
            pass
        check_cli(ev.main, [*EVAL, "--policy", str(run), "--no-progress"], root)


@pytest.fixture(scope="module")
def checkpointed(tmp_path_factory, tiny_train):
    """A finished tiny PPO run with checkpoints (shared by the resume fuzzer)."""
    out = tmp_path_factory.mktemp("fuzz") / "ppo"
    tiny_train(out, "--checkpoint-every", "512")
    return out


@pytest.mark.slow
@settings(
    max_examples=12,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(data=st.data())
def test_a_damaged_run_resumes_or_is_refused_cleanly(data, checkpointed):
    ckpt = runs.latest_checkpoint(checkpointed).relative_to(checkpointed)
    files = [runs.RUN_JSON, runs.MODEL_FILE, runs.VECNORM_FILE]
    files += [str(ckpt / n) for n in (runs.MODEL_FILE, runs.VECNORM_FILE, runs.STATE_FILE)]
    files.append(str(Path(runs.CHECKPOINTS) / runs.LATEST))
    ops = data.draw(damages(files))
    with tempfile.TemporaryDirectory() as d:
        run = Path(d) / "run"
        shutil.copytree(checkpointed, run)
        apply(run, ops, checkpointed)
        argv = ["--resume", str(run), "--timesteps", "1536", "--no-progress", "--no-eval"]
        check_cli(train_main, argv, Path(d))

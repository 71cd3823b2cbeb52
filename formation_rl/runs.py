"""The run directory: its file names, reading and writing, atomic writes, checkpoint layout.

A run directory written by ``train.py`` holds (this module is the one source of truth)::

    run.json             the training configuration, status, step count, wall-clock, steps/s
                         (+ "ray": the node, when trained by a Ray task: formation_rl.cluster)
    model.pt             the final model's weights (:mod:`formation_rl.artifacts`: numbers only)
    vecnormalize.json    its VecNormalize statistics (observation mean/var, reward scale)
    checkpoints/LATEST   name of the newest complete checkpoint, e.g. ``step_000123456``
    checkpoints/step_*/  model.pt, vecnormalize.json, state.json (+ replay_buffer.npz when
                         off-policy); the newest KEEP_CHECKPOINTS are kept
    .lock                held (``flock``) by the one process writing the run
    curve.csv            training episodes: timesteps, episode cost, length (per copy)
    eval_curve.csv       deterministic evaluation during training vs the baseline on fixed seeds
    tb/                  TensorBoard logs
    evaluation.md/.csv   the final comparison with the baseline
    learning_curve.png   the curves (:mod:`formation_rl.curves`)

A shipped policy (:func:`export_run`, ``models/<task>-<conditions>-<mode>-seed<k>/``) keeps
only ``run.json``, ``model.pt`` and ``vecnormalize.json``: still a run directory to
``python -m baselines.evaluate --policy``. Runs written before this layout hold SB3's pickled
``model.zip`` and ``vecnormalize.pkl`` (:data:`LEGACY_FILES`), loaded only on request.

**One writer.** A process that writes a run holds :func:`lock_run` (an ``flock`` on
``.lock``, released by the OS when the process ends, even on SIGKILL); a second one is refused.

**Crash safety.** A checkpoint is written into ``checkpoints/.tmp_<step>`` and renamed, then
``LATEST`` is replaced atomically, so a kill at any moment leaves the previous checkpoint
usable. The final save writes a checkpoint of the final step first, then replaces the final
files one by one (each atomically), then ``run.json`` with status ``"done"``: until then,
:func:`model_dir` gives the newest checkpoint, so a kill leaves a loadable run and a
continued run keeps its earlier model until the new one is complete.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import re
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

RUN_JSON = "run.json"
MODEL_FILE = "model.pt"
VECNORM_FILE = "vecnormalize.json"
REPLAY_FILE = "replay_buffer.npz"
LOCK_FILE = ".lock"
#: SB3's pickled files of runs written before :mod:`formation_rl.artifacts` (model, statistics,
#: replay buffer): loading them can run code, so only on request.
LEGACY_FILES = ("model.zip", "vecnormalize.pkl", "replay_buffer.pkl")
STATE_FILE = "state.json"
CHECKPOINTS = "checkpoints"
LATEST = "LATEST"
CURVE_FILE = "curve.csv"
EVAL_CURVE_FILE = "eval_curve.csv"
TB_DIR = "tb"
EVALUATION_MD = "evaluation.md"
EVALUATION_CSV = "evaluation.csv"
CURVE_PNG = "learning_curve.png"
#: Everything a run writes (removed by :func:`clear_run` before an overwrite).
RUN_FILES = (
    RUN_JSON,
    MODEL_FILE,
    VECNORM_FILE,
    CHECKPOINTS,
    CURVE_FILE,
    EVAL_CURVE_FILE,
    TB_DIR,
    EVALUATION_MD,
    EVALUATION_CSV,
    CURVE_PNG,
    *LEGACY_FILES,
)
#: Checkpoints kept on disk (the newest ones).
KEEP_CHECKPOINTS = 2
#: Keys every checkpoint's state.json has.
STATE_KEYS = ("num_timesteps", "train_seconds", "checkpoint_seconds", "baseline_curve", "config")


# ------------------------------------------------------------------ run.json
def default_run_dir(name: str) -> Path:
    """``runs/<name>``: where a run goes without ``--out``."""
    return Path("runs") / name


def is_run_dir(path: str | Path) -> bool:
    """True if ``path`` is a directory written by ``train.py`` (has ``run.json``)."""
    p = Path(path)
    return p.is_dir() and (p / RUN_JSON).is_file()


def read_run(path: str | Path) -> dict[str, Any]:
    """The ``run.json`` of a run directory (ValueError if it is not one or is unreadable)."""
    p = Path(path)
    if not is_run_dir(p):
        raise ValueError(f"{p} is not a training run directory (no {RUN_JSON}); see train.py")
    try:
        run = json.loads((p / RUN_JSON).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{p / RUN_JSON} is corrupt: {exc}") from None
    if not isinstance(run, dict) or not isinstance(run.get("config"), dict):
        raise ValueError(f"{p / RUN_JSON} is corrupt: no 'config' object")
    return run


#: Entries added to every ``run.json`` this process writes (:func:`annotate`).
_ANNOTATIONS: dict[str, Any] = {}


def write_run(path: Path, run: dict[str, Any]) -> None:
    """Write ``run.json`` atomically (with the entries of an active :func:`annotate`)."""
    atomic_write(path / RUN_JSON, json.dumps({**run, **_ANNOTATIONS}, indent=2))


@contextlib.contextmanager
def annotate(**entries: Any) -> Iterator[None]:
    """While active, every ``run.json`` written in this process also holds ``entries`` (e.g.
    ``ray={"node_id": …}``: where a cluster task trains the run, :mod:`formation_rl.cluster`)."""
    saved = dict(_ANNOTATIONS)
    _ANNOTATIONS.update(entries)
    try:
        yield
    finally:
        _ANNOTATIONS.clear()
        _ANNOTATIONS.update(saved)


def atomic_write(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def atomic_copy(src: Path, dest: Path) -> None:
    """Copy ``src`` to ``dest`` through a temporary file and a rename."""
    tmp = dest.with_name(f".{dest.name}.tmp")
    shutil.copyfile(src, tmp)
    os.replace(tmp, dest)


# ------------------------------------------------------------------ one writer
class RunLockedError(ValueError):
    """Another process is writing the run directory."""


@contextlib.contextmanager
def lock_run(out: Path) -> Iterator[None]:
    """Hold the run directory's writer lock (``flock`` on ``out/.lock``, with this process's
    pid in it); :class:`RunLockedError` naming the holder's pid if another process has it.
    The OS releases it when the process ends, however it ends (no stale locks)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    key = str(out.resolve())
    fd = os.open(out / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        _take(fd, out)
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        _HELD.add(key)
        yield
    finally:
        _HELD.discard(key)
        os.close(fd)  # releases the lock


#: Run directories whose lock this process holds (flock also excludes a second open here).
_HELD: set[str] = set()


def _take(fd: int, out: Path) -> None:
    import fcntl

    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        pid = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        raise RunLockedError(
            f"{out} is being written by another process (pid {pid}); wait for it to end "
            "or choose another --out"
        ) from None


def check_unlocked(out: Path) -> None:
    """:class:`RunLockedError` if another process holds ``out``'s writer lock (creates
    nothing)."""
    if str(Path(out).resolve()) in _HELD:
        return
    try:
        fd = os.open(Path(out) / LOCK_FILE, os.O_RDWR)
    except OSError:
        return  # no lock file (or none we can open): nobody has written here with a lock
    try:
        _take(fd, Path(out))
    finally:
        os.close(fd)


def check_writable(path: Path, arg: str) -> None:
    """ValueError naming ``arg`` unless ``path`` is, or can be created as, a writable directory:
    no file on its way, and its nearest existing folder accepts a new file (checked by
    creating and removing one, which also catches read-only file systems)."""
    import tempfile

    path = Path(path)
    for p in (path, *path.parents):
        if p.exists() or p.is_symlink():
            if not p.is_dir():
                raise ValueError(f"{arg} {str(path)!r}: {str(p)!r} is a file, not a directory")
            try:
                with tempfile.TemporaryFile(dir=p):
                    pass
            except OSError as exc:
                raise ValueError(
                    f"{arg} {str(path)!r}: {str(p)!r} is not writable ({exc})"
                ) from None
            return


# ------------------------------------------------------------------ fresh runs
def check_fresh_out(out: Path, overwrite: bool) -> None:
    """ValueError unless a fresh run may write into ``out``: not a file, and (without
    ``overwrite``) no existing run or other files in it. Touches nothing."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a run directory")
    check_writable(out, "--out")
    if _holds_files(out) and not overwrite:
        what = "a training run" if is_run_dir(out) else "files"
        raise ValueError(
            f"--out {out} already holds {what}; pass --overwrite to replace it, "
            f"--resume {out} to continue it, or choose another --out"
        )
    if overwrite and _holds_files(out) and not is_run_dir(out):
        raise ValueError(f"--overwrite: {out} is not a training run directory; not touching it")


def _holds_files(out: Path) -> bool:
    return out.is_dir() and any(p.name != LOCK_FILE for p in out.iterdir())


def clear_run(out: Path) -> None:
    """Remove what a previous run wrote into ``out`` (other files are left alone)."""
    for name in RUN_FILES:
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink(missing_ok=True)


# ------------------------------------------------------------------ checkpoints
def latest_checkpoint(path: str | Path) -> Path | None:
    """The newest complete checkpoint directory of a run, or None."""
    marker = Path(path) / CHECKPOINTS / LATEST
    if not marker.is_file():
        return None
    try:
        name = marker.read_text().strip()
    except (OSError, UnicodeDecodeError):
        return None
    if not re.fullmatch(r"step_\d+", name):  # never a path out of checkpoints/
        return None
    ckpt = Path(path) / CHECKPOINTS / name
    return ckpt if (ckpt / STATE_FILE).is_file() else None


def save_checkpoint(
    out: Path, steps: int, save_files: Callable[[Path], None], state: dict[str, Any]
) -> Path:
    """Write checkpoint ``step_<steps>``: ``save_files(dir)`` writes model, statistics (and
    buffer), then ``state.json``; the rename and ``LATEST`` make it visible atomically."""
    root = out / CHECKPOINTS
    ckpt = root / f"step_{steps:012d}"
    tmp = root / f".tmp_{steps:012d}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_files(tmp)
    (tmp / STATE_FILE).write_text(json.dumps(state, indent=2))
    shutil.rmtree(ckpt, ignore_errors=True)
    os.replace(tmp, ckpt)
    atomic_write(root / LATEST, ckpt.name)
    for old in sorted(root.glob("step_*"))[:-KEEP_CHECKPOINTS]:
        shutil.rmtree(old, ignore_errors=True)
    return ckpt


def read_checkpoint(ckpt: Path, off_policy: bool) -> dict[str, Any]:
    """The checked ``state.json`` of a checkpoint; ValueError naming the file if it, the model,
    the statistics or (``off_policy``) the replay buffer is missing or corrupt (read as numbers
    only: :mod:`formation_rl.artifacts`)."""
    from formation_rl import artifacts

    path = ckpt / STATE_FILE
    try:
        state = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"checkpoint file {path} is corrupt: {exc}") from None
    missing = [k for k in STATE_KEYS if not isinstance(state, dict) or k not in state]
    if missing:
        raise ValueError(f"checkpoint file {path} is corrupt: missing {missing}")
    steps = state["num_timesteps"]
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise ValueError(f"checkpoint file {path} is corrupt: num_timesteps = {steps!r}")
    if not (ckpt / MODEL_FILE).exists() and (ckpt / LEGACY_FILES[0]).is_file():
        raise ValueError(
            f"checkpoint {ckpt} holds SB3's pickled {LEGACY_FILES[0]} (an older layout), which "
            "is not unpickled; convert the run with scripts/convert_models.py if you trust it"
        )
    try:
        artifacts.read_model(ckpt / MODEL_FILE)
        artifacts.read_vecnormalize(ckpt / VECNORM_FILE)
        if off_policy:
            artifacts.check_replay_buffer(ckpt / REPLAY_FILE)
    except ValueError as exc:
        raise ValueError(f"checkpoint file {exc}") from None
    return state


def has_final(path: Path) -> bool:
    """True if the run finished (``run.json`` status ``"done"``) and its final files exist."""
    try:
        done = read_run(path).get("status") == "done"
    except ValueError:
        return False
    return done and all((Path(path) / n).is_file() for n in (MODEL_FILE, VECNORM_FILE))


def model_dir(path: str | Path, checkpoint: bool = False) -> Path:
    """The folder whose ``model.pt`` and ``vecnormalize.json`` a run's policy is: the run itself
    if it finished (:func:`has_final`) and not ``checkpoint``, else its newest checkpoint (so an
    unfinished or interrupted final save gives the last complete state). ValueError if none."""
    path = Path(path)
    if not checkpoint and has_final(path):
        return path
    ckpt = latest_checkpoint(path)
    if ckpt is None:
        legacy = [n for n in LEGACY_FILES[:2] if (path / n).is_file()]
        if legacy:
            raise ValueError(
                f"run {path} holds only SB3's pickled {' and '.join(legacy)} (an older layout): "
                "unpickling can run code, so it is not loaded by default; convert it with "
                "scripts/convert_models.py, or load it with allow_pickle=True (--unsafe-pickle) "
                "if you trust its origin"
            )
        missing = [str(path / n) for n in (MODEL_FILE, VECNORM_FILE) if not (path / n).is_file()]
        if missing and (path / MODEL_FILE).is_file():
            raise ValueError(f"{' and '.join(missing)} is missing, and the run has no checkpoint")
        raise ValueError(
            f"run {path} has neither a finished final {MODEL_FILE} nor a complete checkpoint"
        )
    return ckpt


def legacy_dir(path: str | Path, checkpoint: bool = False) -> Path:
    """The folder of a run's SB3-pickled model and statistics (:data:`LEGACY_FILES`), the final
    ones unless ``checkpoint`` or missing; ValueError if there are none."""
    path = Path(path)
    names = LEGACY_FILES[:2]
    if not checkpoint and all((path / n).is_file() for n in names):
        return path
    ckpt = latest_checkpoint(path)
    if ckpt is not None and all((ckpt / n).is_file() for n in names):
        return ckpt
    raise ValueError(f"run {path} has no pickled {' and '.join(names)} to load")


# ------------------------------------------------------------------ shipped policies
#: What a shipped policy keeps of its run: enough for ``python -m baselines.evaluate --policy``
#: (run.json last: a folder whose run.json is there is complete).
EXPORT_FILES = (MODEL_FILE, VECNORM_FILE, RUN_JSON)
#: What one part of a shipped policy's folder name may contain.
_NAME_PART = re.compile(r"[A-Za-z0-9_]+(?:[.-][A-Za-z0-9_]+)*")


def export_name(run: dict[str, Any]) -> str:
    """``<task>-<conditions>-<mode>-seed<k>``: a shipped policy's folder name (from run.json);
    ValueError unless every part is a plain name (letters, digits, ``_``, inner ``.``/``-``),
    so the folder stays inside the export root."""
    c = run["config"]
    parts = (c.get("task"), c.get("conditions") or "default", c.get("mode"), f"seed{c.get('seed')}")
    bad = [p for p in parts if not isinstance(p, str) or not _NAME_PART.fullmatch(p)]
    if bad:
        raise ValueError(f"run.json config has parts {bad!r} that are not plain names")
    return "-".join(parts)


def export_run(path: str | Path, root: str | Path) -> Path:
    """Copy a finished run's final model, statistics and run.json (nothing else) to
    ``root/<export_name>/``, each file atomically and run.json last; returns that folder.
    FormationError if the run is unfinished or its name would leave ``root``."""
    from formation_envs.errors import FormationError

    src = Path(path)
    run = read_run(src)
    missing = [n for n in EXPORT_FILES if not (src / n).is_file()]
    if run.get("status") != "done" or missing:
        raise FormationError(
            f"run {src} is not finished (status {run.get('status')!r}, missing "
            f"{missing}); only finished runs can be exported"
        )
    try:
        name = export_name(run)
    except ValueError as exc:
        raise FormationError(f"run {src} cannot be exported: {exc}") from None
    dest = Path(root) / name
    if dest.resolve().parent != Path(root).resolve():
        raise FormationError(f"run {src} cannot be exported: {dest} leaves {root}")
    dest.mkdir(parents=True, exist_ok=True)
    for name in EXPORT_FILES:
        atomic_copy(src / name, dest / name)
    return dest


# ------------------------------------------------------------------ CSV logs
def append_csv(path: Path, header: list[str], rows: list[tuple]) -> None:
    """Append ``rows`` (writing ``header`` first if the file is new)."""
    new = not path.is_file()
    with path.open("a", newline="") as fh:
        w = csv.writer(fh)
        if new:
            w.writerow(header)
        w.writerows(rows)


def truncate_csv(path: Path, column: str, limit: int) -> None:
    """Drop rows whose ``column`` exceeds ``limit`` (logged after a checkpoint; re-done after a
    resume)."""
    if not path.is_file():
        return
    with path.open() as fh:
        rows = list(csv.reader(fh))
    if not rows:
        return
    col = rows[0].index(column)
    kept = [rows[0]] + [r for r in rows[1:] if float(r[col]) <= limit]
    with path.open("w", newline="") as fh:
        csv.writer(fh).writerows(kept)


def read_csv(path: Path) -> list[dict[str, float]]:
    """Rows of a numeric CSV log as dicts (empty if the file does not exist)."""
    if not path.is_file():
        return []
    with path.open() as fh:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]

"""A model's saved state in formats that carry only numbers: loading them runs no code.

* ``model.pt``: ``torch.save`` of a plain dict, read with ``torch.load(weights_only=True)``
  (torch's restricted unpickler: tensors, numbers, strings, lists and dicts only)::

      {"format": 1, "algo": "ppo",
       "params": model.get_parameters(),      # SB3's state dicts: policy and optimisers
       "variables": {"log_ent_coef": tensor}, # SB3's other torch variables (SAC)
       "counters": {"num_timesteps": …, "_n_updates": …, "_episode_num": …}}

  The model itself is rebuilt from the run's validated configuration (algorithm, network;
  spaces from the env) and these numbers are copied into it (:func:`apply_model`).
* ``vecnormalize.json``: SB3 ``VecNormalize``'s statistics and settings — ``obs_rms`` and
  ``ret_rms`` (mean, var, count), ``clip_obs``, ``clip_reward``, ``gamma``, ``epsilon``,
  ``norm_obs``, ``norm_reward``, ``returns`` — as JSON numbers (float64 round-trips exactly).
  As with SB3's ``VecNormalize.load``, a loaded normaliser starts its running returns R at 0.
* ``replay_buffer.npz``: an off-policy replay buffer's arrays, read with
  ``allow_pickle=False``.

SB3's own files (``model.zip``: its ``data`` member is cloudpickled; ``vecnormalize.pkl``)
unpickle arbitrary objects, so they run code from the file; :func:`load_legacy` reads them only
when asked to (``allow_pickle=True`` / ``--unsafe-pickle``), with a warning.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = 1
#: SB3 model counters restored with the weights (``_n_updates``: TD3's policy delay).
COUNTERS = ("num_timesteps", "_n_updates", "_episode_num")
#: The VecNormalize settings saved beside its statistics.
VN_SETTINGS = ("clip_obs", "clip_reward", "gamma", "epsilon", "norm_obs", "norm_reward")
#: The replay buffer arrays saved (those the model's buffer has).
REPLAY_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


class UnsafePickleWarning(UserWarning):
    """A run's files are being unpickled: they can run arbitrary code."""


def _atomic(path: Path, write) -> None:
    """``write(tmp)``, then rename onto ``path`` (a kill leaves the old file or the new one)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


# ------------------------------------------------------------------ model weights
def save_model(model, path: str | Path, algo: str) -> None:
    """Write ``model``'s weights, optimiser states and counters to ``path`` (module docstring)."""
    import torch

    _, variables = model._get_torch_save_params()
    state = {
        "format": FORMAT,
        "algo": algo,
        "params": model.get_parameters(),
        "variables": {n: getattr(model, n).detach().clone() for n in variables},
        "counters": {k: int(getattr(model, k)) for k in COUNTERS},
    }
    _atomic(Path(path), lambda tmp: torch.save(state, tmp))


def read_model(path: str | Path) -> dict[str, Any]:
    """The checked contents of a ``model.pt`` (ValueError naming the file if it is missing,
    truncated, not a weights-only file or lacks an entry); never executes code from it."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path} is missing")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a bad file; all mean the same here
        raise ValueError(f"{path} is corrupt or not a weights-only file: {exc}") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ValueError(f"{path} is not a model file of format {FORMAT}")
    ok = (
        isinstance(state.get("algo"), str)
        and isinstance(state.get("params"), dict)
        and all(isinstance(v, dict) for v in state["params"].values())
        and isinstance(state.get("variables"), dict)
        and all(isinstance(v, torch.Tensor) for v in state["variables"].values())
        and isinstance(state.get("counters"), dict)
        and all(isinstance(state["counters"].get(k), int) for k in COUNTERS)
    )
    if not ok:
        raise ValueError(f"{path} is corrupt: missing or malformed entries")
    return state


def apply_model(model, state: dict[str, Any], algo: str, path: str | Path) -> None:
    """Copy a :func:`read_model` state into a freshly built ``model`` of algorithm ``algo``
    (ValueError naming ``path`` if the algorithm, network or variables differ)."""
    import torch

    if state["algo"] != algo:
        raise ValueError(f"{path} holds a {state['algo']!r} model; the run says {algo!r}")
    _, variables = model._get_torch_save_params()
    if sorted(state["variables"]) != sorted(variables):
        raise ValueError(
            f"{path} has the variables {sorted(state['variables'])}; a {algo} model has "
            f"{sorted(variables)}"
        )
    try:
        model.set_parameters(state["params"], exact_match=True, device="cpu")
        with torch.no_grad():
            for name in variables:
                getattr(model, name).copy_(state["variables"][name])
    except (RuntimeError, ValueError, KeyError, TypeError, IndexError) as exc:
        raise ValueError(f"{path} does not fit the run's {algo} model: {exc}") from None
    for k in COUNTERS:
        setattr(model, k, int(state["counters"][k]))


# ------------------------------------------------------------------ normaliser statistics
def _rms(rms) -> dict[str, Any]:
    return {
        "mean": np.asarray(rms.mean, dtype=float).tolist(),
        "var": np.asarray(rms.var, dtype=float).tolist(),
        "count": float(rms.count),
    }


def save_vecnormalize(vn, path: str | Path) -> None:
    """Write an SB3 ``VecNormalize``'s statistics and settings as JSON (module docstring)."""
    doc = {
        "format": FORMAT,
        "obs_rms": _rms(vn.obs_rms),
        "ret_rms": _rms(vn.ret_rms),
        **{k: vars(vn)[k] for k in VN_SETTINGS},
        # the running returns R (absent from a detached, unpickled normaliser)
        "returns": np.asarray(vars(vn).get("returns", []), dtype=float).tolist(),
    }
    text = json.dumps(doc, allow_nan=False)
    _atomic(Path(path), lambda tmp: tmp.write_text(text))


def _read_rms(doc: Any, key: str, path: Path) -> dict[str, Any]:
    d = doc.get(key)
    try:
        mean = np.asarray(d["mean"], dtype=float)
        var = np.asarray(d["var"], dtype=float)
        count = float(d["count"])
    except (TypeError, KeyError, ValueError) as exc:
        raise ValueError(f"{path}: {key} is malformed ({exc!r})") from None
    if mean.shape != var.shape or not (np.isfinite(mean).all() and np.isfinite(var).all()):
        raise ValueError(f"{path}: {key} mean and var must be finite arrays of one shape")
    if (var < 0).any() or not (math.isfinite(count) and count > 0):
        raise ValueError(f"{path}: {key} needs var ≥ 0 and a positive count")
    return {"mean": mean, "var": var, "count": count}


def read_vecnormalize(path: str | Path) -> dict[str, Any]:
    """The checked statistics of a ``vecnormalize.json`` (ValueError naming the file)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path} is missing: the run's normalisation statistics are needed")
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is corrupt: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ValueError(f"{path} is not a statistics file of format {FORMAT}")
    out = {k: _read_rms(doc, k, path) for k in ("obs_rms", "ret_rms")}
    for k in VN_SETTINGS:
        v = doc.get(k)
        want = bool if k.startswith("norm_") else (int, float)
        if not isinstance(v, want) or (want is not bool and isinstance(v, bool)):
            raise ValueError(f"{path}: {k} = {v!r} is not a {'flag' if want is bool else 'number'}")
        if want is not bool and not (math.isfinite(v) and v > 0):
            raise ValueError(f"{path}: {k} = {v!r} must be a positive number")
        out[k] = v
    return out


def apply_vecnormalize(vn, stats: dict[str, Any], path: str | Path) -> None:
    """Set a ``VecNormalize``'s statistics and settings from :func:`read_vecnormalize`
    (ValueError naming ``path`` if they are for other observations, e.g. another task)."""
    shape = tuple(vn.obs_rms.mean.shape)
    got = stats["obs_rms"]["mean"].shape
    if got != shape or stats["ret_rms"]["mean"].shape != tuple(vn.ret_rms.mean.shape):
        raise ValueError(
            f"{path} holds statistics of observations shaped {got}; this run's learner "
            f"observes {shape} (another task or mode?)"
        )
    for key in ("obs_rms", "ret_rms"):
        rms = getattr(vn, key)
        rms.mean = stats[key]["mean"].copy()
        rms.var = stats[key]["var"].copy()
        rms.count = stats[key]["count"]
    for k in VN_SETTINGS:
        setattr(vn, k, stats[k])
    vn.returns = np.zeros(vn.num_envs)


# ------------------------------------------------------------------ replay buffer
def save_replay_buffer(model, path: str | Path) -> None:
    """Write an off-policy model's replay buffer arrays, ``pos`` and ``full`` as ``.npz``."""
    buf = model.replay_buffer
    arrays = {k: getattr(buf, k) for k in REPLAY_ARRAYS if getattr(buf, k, None) is not None}
    arrays["pos_full"] = np.array([buf.pos, int(buf.full)], dtype=np.int64)

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)

    _atomic(Path(path), write)


def load_replay_buffer(model, path: str | Path) -> None:
    """Fill ``model.replay_buffer`` from :func:`save_replay_buffer`'s file (ValueError naming
    it if it is corrupt or its arrays do not fit the buffer)."""
    path = Path(path)
    buf = model.replay_buffer
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as exc:  # numpy/zipfile raise many types for a bad file
        raise ValueError(f"{path} is corrupt: {exc}") from None
    for k in REPLAY_ARRAYS:
        mine = getattr(buf, k, None)
        if mine is None:
            continue
        if k not in data or data[k].shape != mine.shape:
            raise ValueError(f"{path}: {k} is missing or not shaped {mine.shape}")
    pf = data.get("pos_full")
    if pf is None or pf.shape != (2,) or not 0 <= int(pf[0]) < buf.buffer_size:
        raise ValueError(f"{path}: pos_full is missing or out of range")
    for k in REPLAY_ARRAYS:
        if getattr(buf, k, None) is not None:
            getattr(buf, k)[...] = data[k]
    buf.pos, buf.full = int(pf[0]), bool(pf[1])


def check_replay_buffer(path: str | Path) -> None:
    """ValueError naming ``path`` unless it is a readable ``.npz`` (no pickles)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path} is missing")
    try:
        with np.load(path, allow_pickle=False) as z:
            for k in z.files:
                z[k]
    except Exception as exc:
        raise ValueError(f"{path} is corrupt: {exc}") from None


# ------------------------------------------------------------------ SB3's pickled files
def load_legacy(algo_cls, model_zip: str | Path, vecnorm_pkl: str | Path):
    """(model, VecNormalize) from SB3's ``model.zip`` and ``vecnormalize.pkl``. These are
    unpickled: they run any code they carry. Only for files you trust (warns)."""
    import pickle

    warnings.warn(
        f"unpickling {model_zip} and {vecnorm_pkl}: a pickle can run arbitrary code; load "
        "only files you trust (scripts/convert_models.py writes the safe format)",
        UnsafePickleWarning,
        stacklevel=2,
    )
    try:
        model = algo_cls.load(str(model_zip), device="cpu")
    except Exception as exc:
        raise ValueError(f"{model_zip} cannot be loaded: {exc}") from None
    try:
        with open(vecnorm_pkl, "rb") as fh:
            vn = pickle.load(fh)
    except Exception as exc:
        raise ValueError(f"{vecnorm_pkl} cannot be loaded: {exc}") from None
    return model, vn

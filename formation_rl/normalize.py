"""SB3's VecNormalize with a leaner step: the same numbers, saved as SB3's own class.

:class:`FastVecNormalize` is ``stable_baselines3.common.vec_env.VecNormalize`` with
``step_wait``, ``normalize_obs`` and ``_update_reward`` replaced for one ``Box`` of normalised
observations (anything else takes SB3's own path), operation by operation SB3's arithmetic:

* the statistics: R ← γR + r, and for the observations and R SB3's batch moments
  m = np.mean(x, 0), v = np.var(x, 0) into ``RunningMeanStd.update_from_moments``, with v
  computed about the m already computed (:func:`update_moments`) instead of numpy summing the
  batch a second time inside ``np.var``;
* õ = float32(clip((o − μ_o) / √(σ²_o + ε), ±clip_obs)) in float64, into one temporary and
  without SB3's ``deepcopy`` of the raw observation (the normalised one is a new array anyway);
  the rewards are SB3's ``normalize_reward``;
* the terminal observations of finished sub-environments are found with
  ``np.flatnonzero(dones)`` instead of a Python loop over every sub-environment.

A saved (or pickled, or deep-copied) FastVecNormalize is a plain ``VecNormalize`` with the
same state, so ``VecNormalize.load`` reads it without this package;
:meth:`FastVecNormalize.load` reads any saved VecNormalize back as a FastVecNormalize.
With numba (the ``fast`` extra; :mod:`formation_rl.normalize_numba`, the same numbers) a
training step of a float32 (n, k) observation batch, float64 (n,) rewards and bool dones is one
compiled call (:meth:`FastVecNormalize._train_step`): the observations' moments, SB3's
``update_from_moments`` and õ; R ← γR + r, R's moments and update,
r̃ = float32(clip(r / √(σ²_R + ε), ±clip_reward)), and R ← 0 where done. Like SB3's, the update
assigns new μ, σ² (arrays, or float64 scalars for R) and count c ← n + c to the
``RunningMeanStd``: holders of the old arrays do not see them change. Other batches: a float32
batch's or R's moments and update (:func:`update_moments`) and õ of float32 observations
(terminal ones too) are compiled.
tests/formation_rl/test_normalize.py compares it with the installed SB3's bit for bit.
"""

from __future__ import annotations

import copyreg
import pickle
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from formation_envs.core import numba_chosen

#: numpy ≥ 2's ``np.var(..., mean=)``: the variance about a mean computed by the caller
_VAR_TAKES_MEAN = int(np.__version__.split(".")[0]) >= 2
#: float32, float64 and bool as dtypes (comparing a dtype with one is quicker than with a type)
_F32, _F64, _BOOL = np.dtype(np.float32), np.dtype(np.float64), np.dtype(np.bool_)
#: the dtypes whose ``np.mean`` sums as ``np.var`` does (float16's sums in float32)
_FLOATS = (_F32, _F64)


def update_moments(rms: RunningMeanStd, arr: np.ndarray) -> None:
    """``rms.update(arr)``: SB3's batch moments m = np.mean(arr, 0), v = np.var(arr, 0), then
    its ``update_from_moments``, with v about the m already computed (``np.var(mean=)`` with
    ``np.mean(keepdims=True)``: the same sum and division numpy's ``np.var`` does inside, for
    float32/float64 arrays); compiled where :func:`_compiled` (with ``update_from_moments``
    too where :func:`_compiled_rms`: new μ, σ² assigned, c ← n + c)."""
    if _compiled(arr):
        from formation_rl import normalize_numba

        if _compiled_rms(rms, arr):  # the moments and update_from_moments in one call
            rms.mean, rms.var = normalize_numba.update(arr, rms.mean, rms.var, rms.count)
            rms.count = arr.shape[0] + rms.count  # SB3's new_count = batch_count + count
            return
        rms.update_from_moments(*normalize_numba.moments(arr), arr.shape[0])
        return
    if not (_VAR_TAKES_MEAN and type(arr) is np.ndarray and arr.dtype in _FLOATS):
        rms.update(arr)
        return
    mean = np.mean(arr, axis=0, keepdims=True)
    rms.update_from_moments(mean[0], np.var(arr, axis=0, mean=mean), arr.shape[0])


def _compiled(x: Any) -> bool:
    """Whether :mod:`formation_rl.normalize_numba` takes the batch ``x``: a C-contiguous
    (n ≥ 1, k) float32 ndarray (observations) or (n ≥ 1,) float64 one (returns), with numba
    chosen (:func:`~formation_envs.core.numba_chosen`)."""
    return _batch(x) and numba_chosen()


def _batch(x: Any) -> bool:
    """:func:`_compiled` without asking whether numba is chosen."""
    return (
        type(x) is np.ndarray
        and ((x.ndim == 2 and x.dtype == _F32) or (x.ndim == 1 and x.dtype == _F64))
        and x.shape[0] > 0
        and x.flags.c_contiguous
    )


def _compiled_rms(rms: Any, x: np.ndarray) -> bool:
    """Whether :func:`formation_rl.normalize_numba.update` takes the statistics of a plain
    ``RunningMeanStd`` for the batch ``x`` (:func:`_compiled`): μ, σ² float64 arrays of x's row
    shape (observations, :func:`_fits`) or float64 scalars (R), and a float count c."""
    if type(rms) is not RunningMeanStd or not isinstance(rms.count, float):
        return False
    if x.ndim == 1:
        return _float64_scalar(rms.mean) and _float64_scalar(rms.var)
    return _fits(rms, x.shape[1:])


def _fits(rms: Any, shape: tuple[int, ...]) -> bool:
    """Whether μ, σ² of ``rms`` are float64 arrays of the observations' ``shape``."""
    mean, var = rms.mean, rms.var
    return (
        type(mean) is np.ndarray
        and type(var) is np.ndarray
        and mean.dtype == _F64
        and var.dtype == _F64
        and mean.shape == shape
        and var.shape == shape
    )


def _float64_scalar(a: Any) -> bool:
    """Whether ``a`` is a float, np.float64 or float64 0-d array (SB3's R statistics)."""
    if type(a) is np.float64 or type(a) is float:
        return True
    return type(a) is np.ndarray and a.shape == () and a.dtype == _F64


class FastVecNormalize(VecNormalize):
    """``VecNormalize`` with a leaner ``step_wait`` and ``normalize_obs`` (module docstring)."""

    def _flat(self) -> bool:
        """Whether the observations are one normalised ``Box`` (SB3's ``obs_rms`` is one
        ``RunningMeanStd``), the case this class speeds up."""
        return self.norm_obs and isinstance(self.observation_space, spaces.Box)

    def normalize_obs(self, obs: np.ndarray | dict[str, np.ndarray]) -> Any:
        """õ = float32(clip((o − μ_o) / √(σ²_o + ε), ±clip_obs)), as SB3 computes it (a new
        array; the statistics are not updated)."""
        if not (self._flat() and isinstance(obs, np.ndarray)):
            return super().normalize_obs(obs)
        rms = self.obs_rms
        one = obs.ndim == 1 and obs.dtype == _F32 and obs.flags.c_contiguous
        if (
            (one or (_batch(obs) and obs.ndim == 2))
            and _fits(rms, obs.shape[-1:])
            and numba_chosen()
        ):
            from formation_rl import normalize_numba  # one observation: a batch of 1

            den = np.sqrt(rms.var + self.epsilon)
            return normalize_numba.normalize(obs, rms.mean, den, self.clip_obs)
        x = np.subtract(obs, rms.mean)  # float64, as SB3's obs - obs_rms.mean
        if x.dtype != np.result_type(x, rms.var):  # in place only where SB3's dtype is x's
            return super().normalize_obs(obs)
        np.divide(x, np.sqrt(rms.var + self.epsilon), out=x)
        np.clip(x, -self.clip_obs, self.clip_obs, out=x)
        return x.astype(np.float32)

    def step_wait(self) -> VecEnvStepReturn:
        """SB3's ``VecNormalize.step_wait``: update the statistics (training), normalise the
        observations, the rewards and the finished sub-environments' terminal observations,
        and reset R for them (in training in one compiled call where :meth:`_train_step`
        takes the step)."""
        if not self._flat():
            return super().step_wait()
        obs, rewards, dones, infos = self.venv.step_wait()
        self.old_obs = obs
        self.old_reward = rewards
        step = self._train_step(obs, rewards, dones) if self.training else None
        if step is None:
            if self.training:
                update_moments(self.obs_rms, obs)
            obs = self.normalize_obs(obs)
            if self.training:
                self._update_reward(rewards)
            rewards = self.normalize_reward(rewards)
        else:
            obs, rewards = step
        for k in np.flatnonzero(dones).tolist():
            info = infos[k]
            if "terminal_observation" in info:
                info["terminal_observation"] = self.normalize_obs(info["terminal_observation"])
        if step is None:
            self.returns[dones] = 0
        return obs, rewards, dones, infos

    def _train_step(
        self, obs: np.ndarray, rewards: np.ndarray, dones: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """(õ, r̃) of a training step in one compiled call
        (:func:`~formation_rl.normalize_numba.train_step`): the observation statistics
        updated with o and õ; R ← γR + r, R's statistics updated and r̃; R ← 0 where done.
        None (nothing done) unless o is a float32 (n, k) batch (:func:`_compiled`), r and R
        float64 (n,), ``dones`` bool (n,) and both statistics :func:`_compiled_rms`."""
        rms, ret_rms, ret = self.obs_rms, self.ret_rms, self.returns
        if not (
            _batch(obs)
            and obs.ndim == 2
            and _batch(rewards)
            and type(dones) is np.ndarray
            and dones.dtype == _BOOL
            and type(ret) is np.ndarray
            and ret.dtype == _F64
            and rewards.shape == obs.shape[:1] == dones.shape == ret.shape
            and _compiled_rms(rms, obs)
            and _compiled_rms(ret_rms, rewards)
            and numba_chosen()
        ):
            return None
        from formation_rl import normalize_numba

        n = obs.shape[0]
        rms.mean, rms.var, out_obs, self.returns, ret_rms.mean, ret_rms.var, out_rew = (
            normalize_numba.train_step(
                obs,
                (rms.mean, rms.var, rms.count),
                ret,
                rewards,
                (ret_rms.mean, ret_rms.var, ret_rms.count),
                dones,
                self.gamma,
                self.epsilon,
                self.clip_obs,
                self.clip_reward,
                self.norm_reward,
            )
        )
        rms.count = n + rms.count  # SB3's new_count = batch_count + count
        ret_rms.count = n + ret_rms.count
        return out_obs, out_rew

    def _update_reward(self, reward: np.ndarray) -> None:
        """R ← γR + r, then R's statistics (:func:`update_moments`)."""
        self.returns = self.returns * self.gamma + reward
        update_moments(self.ret_rms, self.returns)

    def __reduce_ex__(self, protocol: Any) -> tuple:
        """Pickle as a plain ``VecNormalize`` with SB3's state (loadable without this package):
        ``object.__new__(VecNormalize)``, then SB3's ``__setstate__``."""
        return copyreg._reconstructor, (VecNormalize, object, None), self.__getstate__()

    @staticmethod
    def load(load_path: str, venv: VecEnv) -> FastVecNormalize:
        """A saved VecNormalize (of either class) as a FastVecNormalize around ``venv``."""
        with open(load_path, "rb") as fh:
            saved = pickle.load(fh)
        fast = FastVecNormalize.__new__(FastVecNormalize)
        fast.__dict__.update(vars(saved))  # SB3's __setstate__ has run: venv is None
        fast.set_venv(venv)
        return fast

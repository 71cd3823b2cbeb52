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
With numba (the ``fast`` extra) the moments and the normalisation of a float32 batch are
compiled (:mod:`formation_rl.normalize_numba`, the same numbers).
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
#: the dtypes whose ``np.mean`` sums as ``np.var`` does (float16's sums in float32)
_FLOATS = (np.dtype(np.float32), np.dtype(np.float64))


def update_moments(rms: RunningMeanStd, arr: np.ndarray) -> None:
    """``rms.update(arr)``: SB3's batch moments m = np.mean(arr, 0), v = np.var(arr, 0), then
    its ``update_from_moments``, with v about the m already computed (``np.var(mean=)`` with
    ``np.mean(keepdims=True)``: the same sum and division numpy's ``np.var`` does inside, for
    float32/float64 arrays)."""
    if _compiled(arr):
        from formation_rl import normalize_numba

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
    return (
        type(x) is np.ndarray
        and (x.dtype, x.ndim) in ((np.float32, 2), (np.float64, 1))
        and x.shape[0] > 0
        and x.flags.c_contiguous
        and numba_chosen()
    )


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
        if _compiled(obs) and obs.ndim == 2 and rms.mean.dtype == rms.var.dtype == np.float64:
            from formation_rl import normalize_numba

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
        and reset R for them."""
        if not self._flat():
            return super().step_wait()
        obs, rewards, dones, infos = self.venv.step_wait()
        self.old_obs = obs
        self.old_reward = rewards
        if self.training:
            update_moments(self.obs_rms, obs)
        obs = self.normalize_obs(obs)
        if self.training:
            self._update_reward(rewards)
        rewards = self.normalize_reward(rewards)
        for k in np.flatnonzero(dones).tolist():
            info = infos[k]
            if "terminal_observation" in info:
                info["terminal_observation"] = self.normalize_obs(info["terminal_observation"])
        self.returns[dones] = 0
        return obs, rewards, dones, infos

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

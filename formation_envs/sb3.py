"""The stable-baselines3 adapter: :class:`SharedPolicyVecEnv`, the per-agent vector env on
SB3's ``VecEnv`` (its behaviour is :class:`formation_envs.vector._SharedPolicyVecEnv`'s).

Importing this module imports stable-baselines3 (and torch): ``pip install
'formation-envs[rl]'``. :mod:`formation_envs.vector` stays free of both.
"""

from __future__ import annotations

try:
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        "SharedPolicyVecEnv needs stable-baselines3: pip install 'formation-envs[rl]'"
    ) from exc

from formation_envs.vector import _SharedPolicyVecEnv

__all__ = ["SharedPolicyVecEnv"]


class SharedPolicyVecEnv(_SharedPolicyVecEnv, VecEnv):
    __doc__ = _SharedPolicyVecEnv.__doc__

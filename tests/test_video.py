"""Video recording from the ``render`` extra: gymnasium's ``RecordVideo`` and SB3's
``VecVideoRecorder`` (both need moviepy) write a video file of a formation episode."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("moviepy")
pytest.importorskip("matplotlib")


def test_gymnasium_record_video_writes_a_file(tmp_path):
    import gymnasium as gym
    from gymnasium.wrappers import RecordVideo

    import formation_envs  # noqa: F401 (registers the ids)

    env = gym.make("formation_envs/Distance-v0", render_mode="rgb_array", max_steps=8)
    env = RecordVideo(
        env, str(tmp_path / "videos"), episode_trigger=lambda k: True, disable_logger=True
    )
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape, np.float32)
    done = False
    while not done:
        _, _, term, trunc, _ = env.step(zero)
        done = term or trunc
    env.close()
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000


@pytest.mark.slow  # about 10 s: moviepy encodes the video
def test_sb3_vec_video_recorder_writes_a_file(tmp_path):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import VecVideoRecorder

    from formation_envs.sb3 import SharedPolicyVecEnv

    venv = SharedPolicyVecEnv("bearing", 2, seed=0, render_mode="rgb_array", max_steps=20)
    venv = VecVideoRecorder(
        venv, str(tmp_path / "videos"), record_video_trigger=lambda step: step == 0, video_length=6
    )
    venv.reset()
    for _ in range(8):
        venv.step(np.zeros((venv.num_envs, 2), np.float32))
    venv.close()
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000

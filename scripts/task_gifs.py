"""Animated GIFs of the paper's baseline on each task, for the README.

Usage::

    python scripts/task_gifs.py                    # docs/figures/tasks/<task>.gif
    python scripts/task_gifs.py --frames 60 --size 240 --speed 4

Each GIF is one episode of ``PassivityController`` (the paper's law, local observations) on the
task's paper example, drawn by the env's own ``render_mode="rgb_array"`` renderer: agents (red),
constraint edges coloured by their error, the target shape as a grey ghost, v* as the blue
arrow. The distance task uses its ``paper_area`` preset (the paper's example 2 plus two signed
areas): the paper's own example 2 converges to a folded shape in which two agents coincide
(docs/paper_results.md). Needs the render extra (matplotlib, Pillow).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from baselines import PassivityController
from baselines.evaluate import episode_frames
from formation_envs.env import FormationParallelEnv

#: (task, preset) drawn, in the README's order.
EPISODES: tuple[tuple[str, str], ...] = (
    ("displacement", "paper"),
    ("distance", "paper_area"),
    ("bearing", "paper"),
    ("angle", "paper"),
    ("heterogeneous", "paper"),
)


def write_gif(path: Path, frames: list[np.ndarray], frame_seconds: float, size: int) -> None:
    """A looping GIF of ``frames`` scaled to ``size`` pixels, one shared palette."""
    from PIL import Image

    images = [Image.fromarray(f).resize((size, size), Image.LANCZOS) for f in frames]
    palette = images[len(images) // 2].quantize(colors=64)
    images = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in images]
    ms = max(20, round(1000 * frame_seconds))
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(
        path, save_all=True, append_images=images[1:], duration=ms, loop=0, optimize=True
    )


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python scripts/task_gifs.py", description=__doc__)
    p.add_argument("--out", type=Path, default=Path("docs/figures/tasks"), help="output folder")
    p.add_argument("--frames", type=int, default=50, help="frames per episode (default 50)")
    p.add_argument("--size", type=int, default=200, help="width = height in pixels (default 200)")
    p.add_argument("--speed", type=float, default=4.0, help="playback × real time (default 4)")
    args = p.parse_args(argv)
    for name, value, low in (("--frames", args.frames, 2), ("--size", args.size, 32)):
        if value < low:
            p.error(f"{name} must be at least {low}, got {value}")
    if not (math.isfinite(args.speed) and args.speed > 0):
        p.error(f"--speed must be a positive number, got {args.speed}")
    if args.out.exists() and not args.out.is_dir():
        p.error(f"--out {args.out} is a file, not a folder")
    for task, preset in EPISODES:
        env = FormationParallelEnv(task, preset=preset, render_mode="rgb_array")
        frames, seconds = episode_frames(env, PassivityController(env), 0, args.frames)
        path = args.out / f"{task}.gif"
        write_gif(path, frames, seconds / args.speed, args.size)
        kb = path.stat().st_size / 1024
        print(f"wrote {path} ({len(frames)} frames, {kb:.0f} KiB)", file=sys.stderr)


if __name__ == "__main__":
    main()

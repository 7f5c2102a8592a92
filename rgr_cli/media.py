"""Rendered episodes as GIF files."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np


def write_gif(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: int = 10) -> Path:
    """Write RGB frames ``(H, W, 3)`` uint8 as a looping GIF; return its path."""
    import imageio.v3 as iio

    if not frames:
        raise ValueError("no frames to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, np.stack(frames), extension=".gif", duration=int(1000 / fps), loop=0)
    return path


def record_episode_gif(make_env, act, n_agents: int, path: str | os.PathLike, fps: int = 10) -> Path:
    """Play one episode in a fresh single-game env built by ``make_env(render_mode)`` and write it as a GIF."""
    from .rollout import render_episode

    venv = make_env("rgb_array")
    try:
        frames = render_episode(venv, act, n_agents)
    finally:
        venv.close()
    return write_gif(frames, path, fps)

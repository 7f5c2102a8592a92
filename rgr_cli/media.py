"""Rendered episodes as GIF files: one team, or several teams on the same seeded episode side by side."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .rollout import Act, render_episode

if TYPE_CHECKING:
    from stable_baselines3.common.vec_env import VecEnv


def write_gif(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: int = 10, hold: float = 1.5) -> Path:
    """Write RGB frames ``(H, W, 3)`` uint8 as a looping GIF; return its path.

    :param fps: frames per second
    :param hold: seconds the last frame stays up before the loop starts again
    """
    from PIL import Image

    if not frames:
        raise ValueError("no frames to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # One palette for every frame, taken from a few of them: quantising each frame on its own is ten times slower
    # and lets the colours drift from frame to frame.
    sample = np.concatenate([*frames[:: max(1, len(frames) // 4)], frames[-1]], axis=0)
    palette = Image.fromarray(sample).quantize(256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE)
    images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    durations = [round(1000 / fps)] * (len(frames) - 1) + [max(round(1000 / fps), round(1000 * hold))]
    images[0].save(path, format="GIF", save_all=True, append_images=images[1:], duration=durations, loop=0)
    return path


def side_by_side(episodes: Sequence[Sequence[np.ndarray]]) -> list[np.ndarray]:
    """Frame ``k`` of every episode in one row, left to right; an episode that ended early holds its last frame.

    :param episodes: the frames of each panel, all of one height
    """
    if not episodes or not all(episodes):
        raise ValueError("every panel needs at least one frame")
    length = max(len(frames) for frames in episodes)
    return [np.concatenate([frames[min(k, len(frames) - 1)] for frames in episodes], axis=1) for k in range(length)]


def record_episode_gif(make_env: Callable[[], VecEnv], teams: Sequence[tuple[str, Act]], path: str | os.PathLike,
                       fps: int = 10, size: int = 512, note: str = "") -> Path:
    """Play one episode per team, each in a fresh env from ``make_env()``, and write them side by side as a GIF.

    ``make_env`` builds the same seeded single-game VecEnv every time, so every team starts from the same state.

    :param make_env: builds a native-backend VecEnv of one game
    :param teams: ``(caption label, team policy)`` per panel, left to right
    :param path: the GIF to write
    :param fps: frames (steps) per second
    :param size: width of one panel in pixels
    :param note: extra caption text of every panel (e.g. the training update)
    """
    from envs.render import EpisodeRenderer

    episodes = []
    for label, act in teams:
        venv = make_env()
        try:
            episodes.append(render_episode(venv, act, EpisodeRenderer(label, size=size, note=note)))
        finally:
            venv.close()
    return write_gif(side_by_side(episodes), path, fps)

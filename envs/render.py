"""Software rendering of one environment to an RGB frame (no display needed)."""

from __future__ import annotations

import numpy as np

_BACKGROUND = (245, 245, 245)
_WALL = (60, 60, 60)
_BASE = (200, 225, 200)
_AGENT = (50, 100, 210)
_OPPONENT = (210, 60, 50)


def _disc(frame: np.ndarray, centre: np.ndarray, radius: float, colour, scale: float, half: float) -> None:
    size = frame.shape[0]
    cx, cy = (centre[0] + half) * scale, (half - centre[1]) * scale
    r = max(radius * scale, 1.5)
    x0, x1 = int(max(cx - r, 0)), int(min(cx + r + 1, size))
    y0, y1 = int(max(cy - r, 0)), int(min(cy + r + 1, size))
    if x0 >= x1 or y0 >= y1:
        return
    ys, xs = np.mgrid[y0:y1, x0:x1]
    inside = (xs + 0.5 - cx) ** 2 + (ys + 0.5 - cy) ** 2 <= r * r
    frame[y0:y1, x0:x1][inside] = colour


def render_frame(task, env: int = 0, size: int = 256) -> np.ndarray:
    """Draw environment ``env`` of a batched task: walls, base (if any), agents, alive opponents.

    :return: ``(size, size, 3)`` uint8 frame, +y up
    """
    cfg = task.config
    half = cfg.arena_half_size
    scale = size / (2.0 * half)
    frame = np.empty((size, size, 3), dtype=np.uint8)
    frame[...] = _BACKGROUND
    frame[:2], frame[-2:], frame[:, :2], frame[:, -2:] = _WALL, _WALL, _WALL, _WALL
    base_radius = getattr(cfg, "base_radius", None)
    if base_radius is not None:
        _disc(frame, np.zeros(2), base_radius, _BASE, scale, half)
    for p in task.opp_pos[env][task.alive[env]]:
        _disc(frame, p, cfg.opponent_size, _OPPONENT, scale, half)
    for p in task.agent_pos[env]:
        _disc(frame, p, cfg.agent_size, _AGENT, scale, half)
    return frame

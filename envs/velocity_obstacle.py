"""A batched Velocity Obstacle planner.

For each planning entity, a set of candidate velocities (``headings`` directions evenly spaced around the
preferred direction, each at ``speeds`` speed levels, plus standing still) is tested against the truncated
velocity-obstacle cones of every obstacle: candidate ``v`` collides with obstacle ``k`` when the relative motion
``x_k - (v - u_k) t`` comes within ``radius`` for some ``t`` in ``[0, horizon]``. The planner returns the
admissible candidate closest to the preferred velocity; when every candidate collides it returns the one with
the least total penetration depth (ties broken by closeness to the preferred velocity).
"""

from __future__ import annotations

import numpy as np

from .physics import norm2

_INADMISSIBLE = 1e6


def candidate_velocities(direction: np.ndarray, max_speed: float, headings: int, speeds: int) -> np.ndarray:
    """Candidates around unit ``direction`` (..., 2): ``(..., headings * speeds + 1, 2)``, index 0 preferred."""
    angles = 2.0 * np.pi * np.arange(headings) / headings
    angles = np.where(angles > np.pi, angles - 2.0 * np.pi, angles)
    order = np.argsort(np.abs(angles), kind="stable")
    cos, sin = np.cos(angles[order]), np.sin(angles[order])
    dx, dy = direction[..., None, 0], direction[..., None, 1]
    rotated = np.stack([cos * dx - sin * dy, sin * dx + cos * dy], axis=-1)  # (..., H, 2)
    levels = max_speed * np.arange(speeds, 0, -1) / speeds  # fastest first
    cands = (rotated[..., None, :, :] * levels[:, None, None]).reshape(*direction.shape[:-1], -1, 2)
    zero = np.zeros((*direction.shape[:-1], 1, 2))
    return np.concatenate([cands, zero], axis=-2)


def plan(
    pos: np.ndarray,
    goal: np.ndarray,
    obstacle_pos: np.ndarray,
    obstacle_vel: np.ndarray,
    *,
    max_speed: float,
    radius: float,
    horizon: float,
    headings: int = 16,
    speeds: int = 2,
) -> np.ndarray:
    """Choose a velocity for every planning entity.

    :param pos: planner positions ``(E, M, 2)``
    :param goal: goal positions ``(E, M, 2)`` (or broadcastable); the preferred velocity points there at
        ``max_speed``
    :param obstacle_pos: obstacle positions ``(E, K, 2)``
    :param obstacle_vel: obstacle velocities ``(E, K, 2)``
    :param radius: combined radius (planner + obstacle + margin)
    :param horizon: only collisions within this time count
    :return: chosen velocities ``(E, M, 2)``
    """
    # float32 and in-place arithmetic: the (E, M, C, K) tensors dominate the cost and are bandwidth bound.
    f32 = np.float32
    pos, obstacle_pos, obstacle_vel = pos.astype(f32), obstacle_pos.astype(f32), obstacle_vel.astype(f32)
    to_goal = np.asarray(goal, dtype=f32) - pos
    dist_goal = norm2(to_goal)[..., None]
    direction = np.where(dist_goal > 1e-9, to_goal / np.maximum(dist_goal, 1e-9), np.array([1.0, 0.0], f32))
    cands = candidate_velocities(direction, max_speed, headings, speeds).astype(f32)  # (E, M, C, 2)
    preferred = cands[..., :1, :]

    # Component-wise: trailing axes of size 2 are slow in numpy. Shapes (E, M, C, K).
    x = (obstacle_pos[:, None, :, 0] - pos[:, :, None, 0])[:, :, None]
    y = (obstacle_pos[:, None, :, 1] - pos[:, :, None, 1])[:, :, None]
    wx = cands[..., 0, None] - obstacle_vel[:, None, None, :, 0]
    wy = cands[..., 1, None] - obstacle_vel[:, None, None, :, 1]
    t_close = x * wx
    t_close += y * wy
    ww = wx * wx
    ww += wy * wy
    np.maximum(ww, 1e-12, out=ww)
    t_close /= ww
    np.clip(t_close, 0.0, horizon, out=t_close)
    wx *= t_close
    wy *= t_close
    np.subtract(x, wx, out=wx)
    np.subtract(y, wy, out=wy)
    wx *= wx
    wy *= wy
    wx += wy
    np.sqrt(wx, out=wx)  # miss distance at closest approach within the horizon
    np.subtract(radius, wx, out=wx)
    np.maximum(wx, 0.0, out=wx)
    penetration = wx.sum(axis=-1)  # (E, M, C)

    deviation = norm2(cands - preferred)
    cost = deviation + np.where(penetration > 0.0, _INADMISSIBLE * (1.0 + penetration), 0.0)
    best = cost.argmin(axis=-1)
    return np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :].astype(np.float64)

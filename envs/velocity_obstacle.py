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
    to_goal = goal - pos
    dist_goal = np.linalg.norm(to_goal, axis=-1, keepdims=True)
    direction = np.where(dist_goal > 1e-9, to_goal / np.maximum(dist_goal, 1e-9), np.array([1.0, 0.0]))
    cands = candidate_velocities(direction, max_speed, headings, speeds)  # (E, M, C, 2)
    preferred = cands[..., :1, :]

    x = (obstacle_pos[:, None, :, :] - pos[:, :, None, :])[:, :, None]  # (E, M, 1, K, 2)
    w = cands[:, :, :, None, :] - obstacle_vel[:, None, None, :, :]  # (E, M, C, K, 2)
    ww = np.einsum("...i,...i->...", w, w)
    t_close = np.clip(np.einsum("...i,...i->...", x, w) / np.maximum(ww, 1e-12), 0.0, horizon)
    closest = x - w * t_close[..., None]
    miss = np.sqrt(np.einsum("...i,...i->...", closest, closest))  # (E, M, C, K)
    penetration = np.clip(radius - miss, 0.0, None).sum(axis=-1)  # (E, M, C)

    deviation = np.linalg.norm(cands - preferred, axis=-1)
    cost = deviation + np.where(penetration > 0.0, _INADMISSIBLE * (1.0 + penetration), 0.0)
    best = cost.argmin(axis=-1)
    return np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]

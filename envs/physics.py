"""MPE-style second-order integration, batched over environments and entities."""

from __future__ import annotations

import numpy as np

# Discrete moves in MPE order: no-op, -x, +x, -y, +y.
MOVES = np.array([[0.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])


def norm2(v: np.ndarray) -> np.ndarray:
    """Euclidean norm of the rows of ``v`` (..., 2); component-wise, faster than einsum on small trailing axes."""
    x, y = v[..., 0], v[..., 1]
    return np.sqrt(x * x + y * y)


def clip_norm(v: np.ndarray, limit: float | np.ndarray) -> np.ndarray:
    """Scale the rows of ``v`` (..., 2) down to a norm of at most ``limit``."""
    scale = np.minimum(1.0, limit / np.maximum(norm2(v), 1e-12))
    return v * scale[..., None]


def integrate(
    pos: np.ndarray,
    vel: np.ndarray,
    accel: np.ndarray,
    *,
    dt: float,
    damping: float,
    max_speed: float,
    wall: float,
) -> None:
    """Advance ``pos`` and ``vel`` (..., 2) in place by one step.

    Velocity is damped, accelerated, capped at ``max_speed``; positions move with the new velocity and stop at
    the walls ``|x| <= wall`` (the velocity component into the wall is lost, an inelastic wall).
    """
    vel *= 1.0 - damping
    vel += accel * dt
    vel[...] = clip_norm(vel, max_speed)
    pos += vel * dt
    hit = np.abs(pos) > wall
    if hit.any():
        np.clip(pos, -wall, wall, out=pos)
        vel[hit] = 0.0


def pairwise_offsets(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Offsets ``b_j - a_i`` as x and y components (E, I, J) and distances (E, I, J) between (E, I, 2), (E, J, 2)."""
    dx = b[:, None, :, 0] - a[:, :, None, 0]
    dy = b[:, None, :, 1] - a[:, :, None, 1]
    return dx, dy, np.sqrt(dx * dx + dy * dy)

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
    # clip_norm in place, per component: broadcasting a scale over a trailing axis of 2 is slow in numpy.
    x, y = vel[..., 0], vel[..., 1]
    scale = np.minimum(1.0, max_speed / np.maximum(np.sqrt(x * x + y * y), 1e-12))
    x *= scale
    y *= scale
    pos += vel * dt
    hit = np.abs(pos) > wall
    if hit.any():
        np.minimum(pos, wall, out=pos)
        np.maximum(pos, -wall, out=pos)
        vel[hit] = 0.0


def pair_table(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Offsets ``b_j - a_i`` as x and y components and distances between ``a`` (E, I, 2) and ``b`` (E, J, 2).

    Each is laid out ``(I, J, E)``, environments last: numpy broadcasts and reduces over ``I`` or ``J`` in long
    contiguous runs there, while with ``(E, I, J)`` it loops over rows as short as the number of opponents.
    """
    ax, ay = np.ascontiguousarray(a[..., 0].T), np.ascontiguousarray(a[..., 1].T)  # (I, E)
    bx, by = np.ascontiguousarray(b[..., 0].T), np.ascontiguousarray(b[..., 1].T)  # (J, E)
    dx = bx[None] - ax[:, None]
    dy = by[None] - ay[:, None]
    return dx, dy, np.sqrt(dx * dx + dy * dy)


def sum_over_first(table: np.ndarray) -> np.ndarray:
    """``(E, J)`` sums over ``I`` of an ``(I, J, E)`` pair table, bitwise what ``.sum(axis=1)`` of the same table
    laid out ``(E, I, J)`` gives: numpy adds the ``I`` terms in index order there, except for a single ``J``, where
    it sums the contiguous run pairwise; the lone-``J`` case is summed in that layout to keep its rounding."""
    if table.shape[1] == 1:
        return np.ascontiguousarray(table[:, 0].T).sum(axis=1)[:, None]
    return np.ascontiguousarray(table.sum(axis=0).T)

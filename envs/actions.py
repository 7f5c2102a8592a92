"""Validation of discrete team actions."""

from __future__ import annotations

import numpy as np

from .physics import MOVES

N_ACTIONS = len(MOVES)


SCRIPTED = -1
"""The move that leaves an entity to its side's scripted rule (an :class:`envs.pool.OpponentPool` member)."""


def validate_actions(actions, n_rows: int, allow_scripted: bool = False) -> np.ndarray:
    """Return ``actions`` as an int64 array of ``n_rows`` moves, or raise ``ValueError`` naming the bad value
    (``allow_scripted``: :data:`SCRIPTED` is a move too)."""
    arr = np.asarray(actions)
    if arr.size != n_rows:
        raise ValueError(f"expected {n_rows} actions, got {arr.size} (shape {arr.shape})")
    arr = arr.reshape(n_rows)
    if arr.dtype.kind not in "iu":
        if arr.dtype.kind not in "fb" or not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
            bad = arr[~(np.isfinite(arr) & (arr == np.round(arr)))] if arr.dtype.kind == "f" else arr
            raise ValueError(f"actions must be integers in [0, {N_ACTIONS}), got {bad[:5].tolist()}")
    low = SCRIPTED if allow_scripted else 0
    if n_rows and (arr.min() < low or arr.max() >= N_ACTIONS):
        bad = arr[(arr < low) | (arr >= N_ACTIONS)]
        raise ValueError(f"action {bad[0].item()!r} is outside the action space Discrete({N_ACTIONS})")
    return arr.astype(np.int64, copy=False)

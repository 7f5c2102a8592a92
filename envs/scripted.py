"""Reference teams that act from the entity observations: a random team and a greedy scripted team."""

from __future__ import annotations

import numpy as np

from sb3_rgr import layout

from .actions import N_ACTIONS
from .physics import MOVES
from .tasks import get_task

# Seconds of opponent motion the greedy pursuer leads its target by, and how much of its own velocity it brakes.
_LEAD = 0.3
_BRAKE = 0.3


def random_actions(n_rows: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform random moves for ``n_rows`` agents."""
    return rng.integers(N_ACTIONS, size=n_rows)


def greedy_actions(obs: dict[str, np.ndarray], task: str) -> np.ndarray:
    """Greedy pursuit, one move per observation row.

    Predator-prey: chase the nearest alive prey. Defender-attacker: chase the alive attacker with the least
    (own distance to it + its distance to the base), i.e. the most urgent threat within reach. The move is the
    one best aligned with the lead point of the target, minus a brake on the agent's own velocity.

    :param obs: layout observations with rows ``(B, ...)``
    :return: ``(B,)`` int64 moves
    """
    rel = obs[layout.OPPONENTS][..., :2]  # (B, M, 2)
    vel = obs[layout.OPPONENTS][..., 2:4]
    alive = obs[layout.OPPONENTS_MASK] > 0.5
    score = np.linalg.norm(rel, axis=-1)
    if get_task(task).name == "defender-attacker":
        score = score + np.linalg.norm(rel + obs[layout.SELF][:, None, :2], axis=-1)
    score = np.where(alive, score, np.inf)
    target = score.argmin(axis=1)
    rows = np.arange(rel.shape[0])
    desired = rel[rows, target] + _LEAD * vel[rows, target] - _BRAKE * obs[layout.SELF][:, 2:4]
    moves = (desired @ MOVES[1:].T).argmax(axis=1) + 1
    return np.where(alive.any(axis=1), moves, 0).astype(np.int64)

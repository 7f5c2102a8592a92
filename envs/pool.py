"""A pool of policies for one side, one member drawn per game at every reset (self-play's opponents)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from .actions import SCRIPTED

SidePolicy = Callable[[dict[str, np.ndarray]], np.ndarray]


class OpponentPool:
    """Plays one side of every game with a member drawn for that game at its reset.

    A member is a side policy (a callable from that side's observations to one move per row, such as
    :class:`sb3_rgr.FrozenPolicy`) or ``None``, the side's scripted rule, whose rows get :data:`SCRIPTED` moves
    that the env resolves. ``shares`` gives each member's probability (they must sum to 1); each member is
    called once per step with the rows of the games it plays, so a policy sees whole games.

    :param members: the side's policies (``None``: its scripted rule)
    :param shares: the probability of each member at a game's reset
    :param seed: seed of the draws
    """

    def __init__(self, members: Sequence[SidePolicy | None], shares: Sequence[float], seed: int = 0) -> None:
        if not members or len(members) != len(shares):
            raise ValueError(f"an opponent pool needs one share per member, got {len(members)} and {len(shares)}")
        p = np.asarray(shares, dtype=np.float64)
        if not np.all(np.isfinite(p)) or (p < 0).any() or not np.isclose(p.sum(), 1.0):
            raise ValueError(f"the pool's shares must be >= 0 and sum to 1, got {list(shares)}")
        self.members, self.shares = list(members), p / p.sum()
        self._rng = np.random.default_rng(seed)
        self.assignment = np.zeros(0, dtype=np.int64)
        """The member playing each game."""

    def reset_games(self, games: np.ndarray, n_envs: int) -> None:
        """Draw a member for each of ``games`` (indices into ``n_envs`` games), as their episodes start."""
        if self.assignment.size != n_envs:
            self.assignment = self._rng.choice(len(self.members), size=n_envs, p=self.shares)
            return
        games = np.asarray(games, dtype=np.int64)
        self.assignment[games] = self._rng.choice(len(self.members), size=games.size, p=self.shares)

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        n_rows = next(iter(obs.values())).shape[0]
        if self.assignment.size == 0 or n_rows % self.assignment.size:
            raise RuntimeError("OpponentPool: reset_games() must be called with the env's game count first")
        per_game = n_rows // self.assignment.size
        moves = np.full(n_rows, SCRIPTED, dtype=np.int64)
        by_row = np.repeat(self.assignment, per_game)
        for k, member in enumerate(self.members):
            rows = np.flatnonzero(by_row == k)
            if member is None or rows.size == 0:
                continue
            moves[rows] = member({key: value[rows] for key, value in obs.items()})
        return moves

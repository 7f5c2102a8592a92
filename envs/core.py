"""The batched simulation core shared by both tasks.

State lives in arrays shaped ``(n_envs, n_entities, 2)``; a step advances every environment at once. Each
environment owns a ``np.random.Generator`` used only when it is reset (spawning and the team key), so an
environment of a batch replays exactly what a single environment seeded the same way does.
"""

from __future__ import annotations

import numpy as np

from sb3_rgr import layout

from .config import TaskConfig
from .physics import MOVES, integrate, pairwise_offsets


class BatchedTask:
    """Base class of a batched adversarial particle task.

    Subclasses provide ``_spawn`` (initial positions of one environment), ``_opponent_accel`` (the scripted
    opponents' policy, batched) and may add events in ``_failure``.

    :param config: the task configuration
    :param n_envs: number of environments stepped together
    """

    def __init__(self, config: TaskConfig, n_envs: int = 1) -> None:
        if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
            raise ValueError(f"n_envs must be an integer >= 1, got {n_envs!r}")
        self.config = config
        self.n_envs = E = int(n_envs)
        self.n_agents = N = config.n_agents
        self.n_opponents = M = config.n_opponents
        self.agent_pos = np.zeros((E, N, 2))
        self.agent_vel = np.zeros((E, N, 2))
        self.opp_pos = np.zeros((E, M, 2))
        self.opp_vel = np.zeros((E, M, 2))
        self.alive = np.zeros((E, M), dtype=bool)
        self.t = np.zeros(E, dtype=np.int64)
        self.team_key = np.zeros(E, dtype=np.float32)
        self.rngs = [np.random.default_rng() for _ in range(E)]
        # For agent i, the indices of its teammates in a fixed order (i removed).
        ally_idx = np.array([[j for j in range(N) if j != i] for i in range(N)], dtype=np.int64).reshape(N, N - 1)
        # Flat row indices of every agent's teammates in the (E * N, 4) table of agent states.
        self._ally_rows = (np.arange(E)[:, None, None] * N + ally_idx[None]).ravel()
        # Flat row indices of the opponents seen by every agent in the (E * M, 4) table of opponent states.
        self._opp_rows = np.repeat(np.arange(E * M).reshape(E, 1, M), N, axis=1).ravel()
        self._catch_dist = config.agent_size + config.opponent_size

    def seed(self, env: int, seed: int | None) -> None:
        """Give environment ``env`` a fresh generator seeded with ``seed``."""
        self.rngs[env] = np.random.default_rng(seed)

    def reset(self, envs: np.ndarray | list[int]) -> None:
        """Start new episodes in the given environments (one generator draw sequence each)."""
        for e in envs:
            rng = self.rngs[e]
            self.team_key[e] = rng.integers(layout.TEAM_KEY_RANGE)
            agent_pos, opp_pos = self._spawn(rng)
            self.agent_pos[e] = agent_pos
            self.opp_pos[e] = opp_pos
        self.agent_vel[envs] = 0.0
        self.opp_vel[envs] = 0.0
        self.alive[envs] = True
        self.t[envs] = 0

    def step(self, actions: np.ndarray) -> dict[str, np.ndarray]:
        """Advance every environment by one step.

        :param actions: discrete moves, shape ``(E, N)``, already validated
        :return: per-environment arrays ``reward``, ``terminated``, ``truncated``, ``success``, ``failure``,
            ``captures`` (opponents removed this step) and ``alive`` (opponents left)
        """
        cfg = self.config
        # Removed opponents keep their last position but never move again.
        opp_accel = self._opponent_accel() * self.alive[..., None]
        integrate(
            self.agent_pos, self.agent_vel, MOVES[actions] * cfg.agent_accel, dt=cfg.dt, damping=cfg.damping,
            max_speed=cfg.agent_max_speed, wall=cfg.arena_half_size - cfg.agent_size,
        )
        integrate(
            self.opp_pos, self.opp_vel, opp_accel, dt=cfg.dt, damping=cfg.damping,
            max_speed=cfg.opponent_max_speed, wall=cfg.arena_half_size - cfg.opponent_size,
        )

        _, _, dist = pairwise_offsets(self.agent_pos, self.opp_pos)  # (E, N, M)
        caught = (dist < self._catch_dist).any(axis=1) & self.alive
        self.alive &= ~caught
        self.opp_vel[caught] = 0.0
        captures = caught.sum(axis=1)
        n_alive = self.alive.sum(axis=1)

        failure = self._failure()
        success = (n_alive == 0) & ~failure
        self.t += 1
        terminated = success | failure
        truncated = (self.t >= cfg.max_cycles) & ~terminated

        nearest = np.where(self.alive[:, None, :], dist, np.inf).min(axis=1)  # (E, M)
        shaping = np.where(self.alive, nearest, 0.0).sum(axis=1) / np.maximum(n_alive, 1)
        reward = (
            cfg.capture_reward * captures
            + cfg.success_reward * success
            - self._failure_penalty() * failure
            - cfg.distance_coef * shaping
        )
        return {
            "reward": reward.astype(np.float32),
            "terminated": terminated,
            "truncated": truncated,
            "success": success,
            "failure": failure,
            "captures": captures,
            "alive": n_alive,
        }

    def observe(self, envs: np.ndarray | slice = slice(None)) -> dict[str, np.ndarray]:
        """Entity observations of every agent of the given environments, rows team-contiguous.

        :return: the layout's keys, each ``(len(envs) * N, ...)`` float32
        """
        f32 = np.float32
        E, N, M = self.n_envs if isinstance(envs, slice) else len(envs), self.n_agents, self.n_opponents
        # Tables are built as flat row gathers minus repeated observer rows: numpy broadcasting over small
        # trailing axes is several times slower than contiguous row operations.
        own = np.concatenate([self.agent_pos[envs], self.agent_vel[envs]], axis=-1).astype(f32).reshape(E * N, 4)
        origin = own.copy()
        origin[:, 2:] = 0.0
        allies = own.take(self._ally_rows[: E * N * (N - 1)], axis=0)
        allies -= np.repeat(origin, N - 1, axis=0)
        opp = np.concatenate([self.opp_pos[envs], self.opp_vel[envs]], axis=-1).astype(f32).reshape(E * M, 4)
        opponents = opp.take(self._opp_rows[: E * N * M], axis=0)
        opponents -= np.repeat(origin, M, axis=0)
        mask = np.repeat(self.alive[envs].astype(f32), N, axis=0)  # (E * N, M)
        opponents *= mask.reshape(-1, 1)
        team = np.stack([self.team_key[envs], self.t[envs].astype(f32)], axis=-1)  # (E, 2)
        return {
            layout.SELF: own,
            layout.ALLIES: allies.reshape(E * N, N - 1, 4),
            layout.ALLIES_MASK: np.ones((E * N, N - 1), dtype=f32),
            layout.OPPONENTS: opponents.reshape(E * N, M, 4),
            layout.OPPONENTS_MASK: mask,
            layout.TEAM: np.repeat(team, N, axis=0),
        }

    def _spawn(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _opponent_accel(self) -> np.ndarray:
        raise NotImplementedError

    def _failure(self) -> np.ndarray:
        return np.zeros(self.n_envs, dtype=bool)

    def _failure_penalty(self) -> float:
        return 0.0

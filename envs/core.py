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

    entity_extras = 0
    """Task columns after the layout's entity columns (see :meth:`_entity_extras`)."""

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
        :return: ``reward`` per agent ``(E, N)`` (see :attr:`TaskConfig.reward`) and per-environment arrays
            ``terminated``, ``truncated``, ``success``, ``failure``, ``captures`` (opponents removed this step)
            and ``alive`` (opponents left)
        """
        cfg = self.config
        individual = cfg.reward == "individual"
        if individual:
            phi_before = self._potential(pairwise_offsets(self.agent_pos, self.opp_pos)[2], self.alive)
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
        touching = (dist < self._catch_dist) & self.alive[:, None, :]
        caught = touching.any(axis=1)
        self.alive &= ~caught
        self.opp_vel[caught] = 0.0
        captures = caught.sum(axis=1)
        n_alive = self.alive.sum(axis=1)

        failure = self._failure()
        success = (n_alive == 0) & ~failure
        self.t += 1
        terminated = success | failure
        timeout = (self.t >= cfg.max_cycles) & ~terminated
        if cfg.clock:
            terminated = terminated | timeout
            truncated = np.zeros_like(timeout)
        else:
            truncated = timeout

        outcome = cfg.success_reward * success - self._failure_penalty() * failure  # (E,)
        if individual:
            # The potential ends at 0 when the task ends (success or failure, not a clock's timeout): an agent far
            # from the prey when time runs out keeps its shortfall instead of being paid 10 x distance for it.
            phi_after = np.where((success | failure)[:, None], 0.0, self._potential(dist, self.alive))
            # Each removed opponent's credit goes to the agents touching it, split evenly.
            credit = (touching / np.maximum(touching.sum(axis=1, keepdims=True), 1)).sum(axis=2)  # (E, N)
            reward = (
                cfg.shaping_gamma * phi_after - phi_before + cfg.capture_reward * credit + outcome[:, None]
            )
        else:
            nearest = np.where(self.alive[:, None, :], dist, np.inf).min(axis=1)  # (E, M)
            shaping = np.where(self.alive, nearest, 0.0).sum(axis=1) / np.maximum(n_alive, 1)
            team = cfg.capture_reward * captures + outcome - cfg.distance_coef * shaping
            reward = np.repeat(team[:, None], self.n_agents, axis=1)
        return {
            "reward": reward.astype(np.float32),
            "terminated": terminated,
            "truncated": truncated,
            "success": success,
            "failure": failure,
            "captures": captures,
            "alive": n_alive,
        }

    def _potential(self, dist: np.ndarray, alive: np.ndarray) -> np.ndarray:
        """``phi`` of every agent ``(E, N)``: minus ``potential_coef`` times its distance to the nearest alive
        opponent, 0 where none is alive; ``dist`` is ``(E, N, M)``."""
        nearest = np.where(alive[:, None, :], dist, np.inf).min(axis=2)
        return np.where(np.isfinite(nearest), -self.config.potential_coef * nearest, 0.0)

    def observe(self, envs: np.ndarray | slice = slice(None)) -> dict[str, np.ndarray]:
        """Entity observations of every agent of the given environments, rows team-contiguous.

        :return: the layout's keys, each ``(len(envs) * N, ...)`` float32; entity rows carry the columns of
            :mod:`sb3_rgr.layout` (``entity_dim`` of them)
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
        ally_extras = opp_extras = None
        if self.entity_extras:
            ally_extras = self._entity_extras(self.agent_pos[envs]).reshape(E * N, -1).take(
                self._ally_rows[: E * N * (N - 1)], axis=0)
            opp_extras = self._entity_extras(self.opp_pos[envs]).reshape(E * M, -1).take(
                self._opp_rows[: E * N * M], axis=0)
        allies = layout.entity_rows(allies[:, :2], allies[:, 2:], extras=ally_extras)
        opponents = layout.entity_rows(opponents[:, :2], opponents[:, 2:], mask.reshape(-1), opp_extras)
        team = np.stack([self.team_key[envs], self.t[envs].astype(f32)], axis=-1)  # (E, 2)
        if self.config.clock:
            left = 1.0 - self.t[envs].astype(f32) / f32(self.config.max_cycles)
            own = np.concatenate([own, np.repeat(left, N)[:, None]], axis=1)
        return {
            layout.SELF: own,
            layout.ALLIES: allies.reshape(E * N, N - 1, self.entity_dim),
            layout.ALLIES_MASK: np.ones((E * N, N - 1), dtype=f32),
            layout.OPPONENTS: opponents.reshape(E * N, M, self.entity_dim),
            layout.OPPONENTS_MASK: mask,
            layout.TEAM: np.repeat(team, N, axis=0),
        }

    @property
    def self_dim(self) -> int:
        """Columns of the self row: position, velocity and, with ``clock``, the fraction of the episode left."""
        return 4 + int(self.config.clock)

    @property
    def entity_dim(self) -> int:
        """Columns of an entity row: the layout's :data:`~sb3_rgr.layout.ENTITY_DIM` plus the task's extras."""
        return layout.ENTITY_DIM + self.entity_extras

    def _entity_extras(self, world_pos: np.ndarray) -> np.ndarray:
        """Task columns of entities at world positions ``(E, K, 2)``: ``(E, K, entity_extras)``."""
        raise NotImplementedError

    def _spawn(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _opponent_accel(self) -> np.ndarray:
        raise NotImplementedError

    def _failure(self) -> np.ndarray:
        return np.zeros(self.n_envs, dtype=bool)

    def _failure_penalty(self) -> float:
        return 0.0

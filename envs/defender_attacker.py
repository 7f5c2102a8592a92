"""Defender-attacker: the learning defenders intercept Velocity-Obstacle attackers heading to the base."""

from __future__ import annotations

import numpy as np

from . import velocity_obstacle
from .config import DefenderAttackerConfig
from .core import BatchedTask
from .physics import clip_norm, norm2

_BASE = np.zeros(2)


class DefenderAttackerTask(BatchedTask):
    """Batched defender-attacker with the base at the origin.

    Each alive attacker plans a velocity with :func:`velocity_obstacle.plan` (preferred: straight to the base at
    full speed; obstacles: every defender, radius ``agent_size + opponent_size + vo_margin``, horizon
    ``vo_horizon``) and accelerates toward it (at most ``opponent_accel``). Within a step, eliminations are
    resolved before base arrivals: an attacker touched by a defender cannot score in the same step.
    """

    config: DefenderAttackerConfig
    entity_extras = 1  # layout.BASE_DIST: every teammate's and attacker's distance to the base
    opponents_win_time_outs = False  # the attackers win by reaching the base; a time-out is a draw

    def _spawn(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        r = np.sqrt(rng.uniform(0.0, 1.0, self.n_agents)) * cfg.defender_spawn_radius
        a = rng.uniform(0.0, 2.0 * np.pi, self.n_agents)
        defenders = np.stack([r * np.cos(a), r * np.sin(a)], axis=-1)
        r = rng.uniform(cfg.attacker_spawn_min, cfg.attacker_spawn_max, self.n_opponents)
        a = rng.uniform(0.0, 2.0 * np.pi, self.n_opponents)
        # A spawn ring wider than the arena is cut by the walls: those attackers start against the wall.
        lim = cfg.arena_half_size - cfg.opponent_size
        attackers = np.clip(np.stack([r * np.cos(a), r * np.sin(a)], axis=-1), -lim, lim)
        return defenders, attackers

    def _opponent_accel(self) -> np.ndarray:
        cfg = self.config
        desired = velocity_obstacle.plan(
            self.opp_pos, _BASE, self.agent_pos, self.agent_vel,
            max_speed=cfg.opponent_max_speed,
            radius=cfg.agent_size + cfg.opponent_size + cfg.vo_margin,
            horizon=cfg.vo_horizon, headings=cfg.vo_headings, speeds=cfg.vo_speeds,
        )
        # The acceleration that would reach the desired velocity in one step, within the attacker's limit.
        needed = (desired - self.opp_vel * (1.0 - cfg.damping)) / cfg.dt
        return clip_norm(needed, cfg.opponent_accel)

    def _entity_extras(self, world_pos: np.ndarray) -> np.ndarray:
        return norm2(world_pos)[..., None]

    def _failure(self) -> np.ndarray:
        reach = self.config.base_radius + self.config.opponent_size
        return ((norm2(self.opp_pos) < reach) & self.alive).any(axis=1)

    def _failure_penalty(self) -> float:
        return self.config.failure_penalty

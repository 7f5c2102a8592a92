"""Predator-prey: the learning predators eat scripted prey that flee by repulsion."""

from __future__ import annotations

import numpy as np

from .config import PredatorPreyConfig
from .core import BatchedTask
from .physics import norm2, sum_over_first


class PredatorPreyTask(BatchedTask):
    """Batched predator-prey.

    Prey policy: each alive prey steers along the sum of repulsions from the predators closer than
    ``repulsion_range`` (weight falling linearly from ``repulsion_gain`` at contact to 0 at the range edge) and from
    the walls closer than ``wall_range`` (weight falling linearly from ``wall_gain`` to 0), accelerating with
    ``opponent_accel`` times that force (saturating at a force of norm 1), capped at ``opponent_max_speed``.
    """

    config: PredatorPreyConfig

    def _spawn(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        agents, prey = self._spawn_many([rng])
        return agents[0], prey[0]

    def _spawn_many(self, rngs: list[np.random.Generator]) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        lim = 0.9 * cfg.arena_half_size
        N, M = self.n_agents, self.n_opponents
        draws = [(rng.uniform(-lim, lim, (N, 2)), rng.uniform(-lim, lim, (M, 2))) for rng in rngs]
        agents = np.array([a for a, _ in draws]).reshape(-1, N, 2)
        prey = np.array([p for _, p in draws]).reshape(-1, M, 2)
        # Resample crowded prey a bounded number of times; a crowded arena may leave a few close. The check runs on
        # all environments still crowded at once; only the redraws, from each one's own generator, go one by one.
        active = np.arange(len(rngs))
        for _ in range(64):
            p, a = prey[active], agents[active]
            # Component-wise squared distances: bitwise what summing a trailing axis of 2 gives, without its cost.
            dx = p[:, :, None, 0] - a[:, None, :, 0]
            dy = p[:, :, None, 1] - a[:, None, :, 1]
            crowded = (dx * dx + dy * dy).min(axis=2) < cfg.spawn_clearance**2  # (A, M)
            counts = crowded.sum(axis=1)
            still = counts > 0
            if not still.any():
                break
            active, crowded, counts = active[still], crowded[still], counts[still]
            p = p[still]
            # Boolean assignment fills environments in order, matching the concatenated redraws.
            p[crowded] = np.concatenate([rngs[k].uniform(-lim, lim, (c, 2)) for k, c in
                                         zip(active.tolist(), counts.tolist())])
            prey[active] = p
        return agents, prey

    def _opponent_accel(self) -> np.ndarray:
        cfg = self.config
        dx, dy, dist = self._pairs()  # predator -> prey, (N, M, E)
        weight = np.maximum(1.0 - dist / cfg.repulsion_range, 0.0)
        weight *= cfg.repulsion_gain
        weight /= np.maximum(dist, 1e-9)
        away = np.stack([sum_over_first(dx * weight), sum_over_first(dy * weight)], axis=-1)  # (E, M, 2)
        edge = cfg.arena_half_size
        near_low = np.clip(1.0 - (self.opp_pos + edge) / cfg.wall_range, 0.0, None)
        near_high = np.clip(1.0 - (edge - self.opp_pos) / cfg.wall_range, 0.0, None)
        force = away + cfg.wall_gain * (near_low - near_high)
        return force * (cfg.opponent_accel / np.maximum(norm2(force), 1.0))[..., None]

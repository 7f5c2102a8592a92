"""``defender_attacker_v0``: N learning defenders against M Velocity-Obstacle attackers."""

from __future__ import annotations

from .parallel_env import AdversarialParallelEnv


def parallel_env(
    n_agents: int = 2, n_opponents: int = 3, max_cycles: int = 50, render_mode: str | None = None, **options
) -> AdversarialParallelEnv:
    """The PettingZoo ParallelEnv; ``options`` are those of :class:`envs.config.DefenderAttackerConfig`."""
    return AdversarialParallelEnv(
        "defender-attacker", render_mode=render_mode, n_agents=n_agents, n_opponents=n_opponents,
        max_cycles=max_cycles, **options,
    )

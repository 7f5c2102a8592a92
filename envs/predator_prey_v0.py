"""``predator_prey_v0``: N learning predators against M scripted repulsion prey."""

from __future__ import annotations

from .parallel_env import AdversarialParallelEnv


def parallel_env(
    n_agents: int = 5, n_opponents: int = 2, max_cycles: int = 50, render_mode: str | None = None, **options
) -> AdversarialParallelEnv:
    """The PettingZoo ParallelEnv; ``options`` are those of :class:`envs.config.PredatorPreyConfig`."""
    return AdversarialParallelEnv(
        "predator-prey", render_mode=render_mode, n_agents=n_agents, n_opponents=n_opponents,
        max_cycles=max_cycles, **options,
    )

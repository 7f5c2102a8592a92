"""The PettingZoo ``ParallelEnv`` view of one environment of a batched task."""

from __future__ import annotations

import functools

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from sb3_rgr import layout

from .actions import N_ACTIONS, validate_actions
from .render import render_frame
from .tasks import get_task, make_config


class AdversarialParallelEnv(ParallelEnv):
    """A single environment of ``task``; see :mod:`envs.config` for the options.

    :param task: ``"predator-prey"`` or ``"defender-attacker"``
    :param render_mode: ``None`` or ``"rgb_array"``
    :param options: task options (sizes, ``max_cycles``, physics, rewards); unknown ones raise ``ValueError``
    """

    metadata = {"render_modes": ["rgb_array"], "is_parallelizable": True, "render_fps": 10}

    def __init__(self, task: str, render_mode: str | None = None, **options) -> None:
        spec = get_task(task)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config = make_config(task, **options)
        self.metadata = {**self.metadata, "name": spec.env_name}
        self.render_mode = render_mode
        self._task = spec.task_cls(self.config, n_envs=1)
        n = self.config.n_agents
        self.possible_agents = [f"{spec.agent_prefix}_{i}" for i in range(n)]
        self.agents: list[str] = []
        self._observation_space = layout.make_space(
            n, self.config.n_opponents, self_dim=self._task.self_dim, entity_dim=self._task.entity_dim,
            **self.config.table_rows(),
        )
        self._action_space = spaces.Discrete(N_ACTIONS)

    @functools.cache  # noqa: B019 - one space object per agent, as PettingZoo expects
    def observation_space(self, agent: str) -> spaces.Dict:
        return self._observation_space

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Discrete:
        return self._action_space

    def reset(self, seed: int | None = None, options: dict | None = None):
        # Reset options carry nothing for these tasks; PettingZoo's API test requires they be accepted.
        if seed is not None:
            self._task.seed(0, seed)
        self._task.reset([0])
        self.agents = list(self.possible_agents)
        # Empty reset infos: SuperSuit merges them over the final step's infos of the previous episode.
        return self._split(self._task.observe()), {a: {} for a in self.agents}

    def step(self, actions: dict):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"missing actions for agents {missing}")
        moves = validate_actions([actions[a] for a in self.agents], len(self.agents))
        out = self._task.step(moves[None])
        obs = self._split(self._task.observe())
        rewards = out["reward"][0].tolist()
        term, trunc = bool(out["terminated"][0]), bool(out["truncated"][0])
        agents = self.agents
        if term or trunc:
            self.agents = []
        return (
            obs,
            dict(zip(agents, rewards)),
            {a: term for a in agents},
            {a: trunc for a in agents},
            {a: game_info(out) for a in agents},
        )

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        return render_frame(self._task)

    def close(self) -> None:
        pass

    def _split(self, rows: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
        return {a: {k: v[i] for k, v in rows.items()} for i, a in enumerate(self.possible_agents)}


def game_info(out: dict) -> dict:
    """The info of a step of a single game (``n_envs=1``) from the core's step arrays."""
    return {
        "opponents_alive": int(out["alive"][0]),
        "captures": int(out["captures"][0]),
        "success": bool(out["success"][0]),
    }

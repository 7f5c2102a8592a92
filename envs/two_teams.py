"""Both teams as learners: a PettingZoo ``ParallelEnv`` whose agents are the team and its opponents.

One game of a batched task (``n_envs=1``) where the opponents take moves instead of following their scripted rule:
``predator_0..N-1`` against ``prey_0..M-1``, or ``defender_0..N-1`` against ``attacker_0..M-1``. The team observes
with :meth:`~envs.core.BatchedTask.observe`, the opponents with :meth:`~envs.core.BatchedTask.observe_opponents`,
both in the entity layout of :mod:`sb3_rgr.layout`; every agent has ``Discrete(5)`` moves.

A removed opponent leaves ``agents`` the PettingZoo way: the step that removes it reports it terminated, with that
step's reward and its zero observation, and it gets no further entries. The two sides have different observation
spaces, so SuperSuit's vector wrapper, which wants one space for every agent, does not take this env as it is.
"""

from __future__ import annotations

import functools

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from sb3_rgr import layout

from .actions import N_ACTIONS, validate_actions
from .parallel_env import game_info
from .render import render_frame
from .tasks import get_task, make_config

VERSION = 0
"""Version of the two-teams environments, the ``_v0`` of their names."""


class TwoTeamsParallelEnv(ParallelEnv):
    """One game of ``task`` with both sides as PettingZoo agents; see :mod:`envs.config` for the options.

    :param task: ``"predator-prey"`` or ``"defender-attacker"``
    :param seed: seed of the first ``reset()`` that passes none (``None``: fresh entropy)
    :param render_mode: ``None`` or ``"rgb_array"``
    :param options: task options (sizes, ``max_cycles``, physics, rewards); unknown ones raise ``ValueError``
    """

    metadata = {"render_modes": ["rgb_array"], "is_parallelizable": True, "render_fps": 10}

    def __init__(self, task: str, seed: int | None = None, render_mode: str | None = None, **options) -> None:
        spec = get_task(task)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
            raise ValueError(f"seed must be a non-negative integer or None, got {seed!r}")
        self.config = make_config(task, **options)
        name = f"{spec.env_name.rsplit('_v', 1)[0]}_two_teams_v{VERSION}"
        self.metadata = {**self.metadata, "name": name}
        self.render_mode = render_mode
        self._task = spec.task_cls(self.config, n_envs=1)
        self._pending_seed = seed
        N, M = self.config.n_agents, self.config.n_opponents
        self.team_agents = [f"{spec.agent_prefix}_{i}" for i in range(N)]
        self.opponent_agents = [f"{spec.opponent_prefix}_{j}" for j in range(M)]
        self.possible_agents = self.team_agents + self.opponent_agents
        self.agents: list[str] = []
        if self.config.identities:
            raise ValueError("observed_allies / observed_opponents shape the team's observation only; in a game of "
                             "two learning teams every agent observes every entity")
        dims = {"self_dim": self._task.self_dim, "entity_dim": self._task.entity_dim}
        team_space, opponent_space = layout.make_space(N, M, **dims), layout.make_space(M, N, **dims)
        self._observation_spaces = {a: team_space for a in self.team_agents}
        self._observation_spaces.update({a: opponent_space for a in self.opponent_agents})
        self._action_space = spaces.Discrete(N_ACTIONS)
        self._slot = {a: j for j, a in enumerate(self.opponent_agents)}

    @functools.cache  # noqa: B019 - one space object per agent, as PettingZoo expects
    def observation_space(self, agent: str) -> spaces.Dict:
        return self._observation_spaces[agent]

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Discrete:
        return self._action_space

    def reset(self, seed: int | None = None, options: dict | None = None):
        # Reset options carry nothing for these tasks; PettingZoo's API test requires they be accepted.
        seed, self._pending_seed = (self._pending_seed if seed is None else seed), None
        if seed is not None:
            self._task.seed(0, seed)
        self._task.reset([0])
        self.agents = list(self.possible_agents)
        return self._observations(self.agents), {a: {} for a in self.agents}

    def step(self, actions: dict):
        """Move both sides; ``actions`` holds a move for every agent in :attr:`agents` (those of agents that have
        left are ignored, names outside :attr:`possible_agents` raise ``ValueError``)."""
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset()")
        unknown = [a for a in actions if a not in self._observation_spaces]
        if unknown:
            raise ValueError(f"actions for unknown agents {unknown}; the agents are {self.possible_agents}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"missing actions for agents {missing}")
        team = validate_actions([actions[a] for a in self.team_agents], len(self.team_agents))
        # A removed opponent does not move, whatever its slot holds.
        playing = [a for a in self.agents if a in self._slot]
        moves = np.zeros(len(self.opponent_agents), dtype=np.int64)
        moves[[self._slot[a] for a in playing]] = validate_actions([actions[a] for a in playing], len(playing))
        out = self._task.step(team[None], moves[None])
        agents = self.agents
        obs = self._observations(agents)
        rewards = dict(zip(self.team_agents, out["reward"][0].tolist()))
        rewards.update(zip(self.opponent_agents, out["opponent_reward"][0].tolist()))
        term, trunc = bool(out["terminated"][0]), bool(out["truncated"][0])
        alive = dict(zip(self.opponent_agents, self._task.alive[0].tolist()))
        terminations = {a: term or not alive.get(a, True) for a in agents}
        truncations = {a: trunc for a in agents}
        info = {**game_info(out), "failure": bool(out["failure"][0])}
        self.agents = [] if term or trunc else [a for a in agents if not terminations[a]]
        return obs, {a: rewards[a] for a in agents}, terminations, truncations, {a: dict(info) for a in agents}

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        return render_frame(self._task)

    def close(self) -> None:
        pass

    def _observations(self, agents: list[str]) -> dict[str, dict[str, np.ndarray]]:
        """Observations of ``agents``, team rows from :meth:`observe`, opponent rows from
        :meth:`observe_opponents`."""
        rows = dict(zip(self.team_agents, _split(self._task.observe())))
        rows.update(zip(self.opponent_agents, _split(self._task.observe_opponents())))
        return {a: rows[a] for a in agents}


def _split(rows: dict[str, np.ndarray]) -> list[dict[str, np.ndarray]]:
    """Per-row dicts of a batch of layout observations."""
    return [dict(zip(rows, values)) for values in zip(*rows.values())]


def two_teams_env(
    task: str,
    n_agents: int | None = None,
    n_opponents: int | None = None,
    seed: int | None = None,
    render_mode: str | None = None,
    **options,
) -> TwoTeamsParallelEnv:
    """The two-teams PettingZoo env of ``task``: ``predator_prey_two_teams_v0`` or ``defender_attacker_two_teams_v0``.

    :param task: ``"predator-prey"`` or ``"defender-attacker"``
    :param n_agents: team size (task default when ``None``)
    :param n_opponents: number of opponents (task default when ``None``)
    :param seed: seed of the first ``reset()`` that passes none
    :param render_mode: ``None`` or ``"rgb_array"``
    :param options: task options, see :mod:`envs.config`
    """
    sizes = {"n_agents": n_agents, "n_opponents": n_opponents}
    options.update({k: v for k, v in sizes.items() if v is not None})
    return TwoTeamsParallelEnv(task, seed=seed, render_mode=render_mode, **options)

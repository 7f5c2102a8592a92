"""Bring an existing flat-observation PettingZoo env to the entity layout.

:class:`FlatLayoutAdapter` wraps a PettingZoo ``ParallelEnv`` whose observations are flat vectors. A
:class:`FlatLayout` declares where the agent's own position / velocity, each teammate's and
opponent's relative position / velocity and each landmark's (static entity's) relative position sit in that
vector; the adapter turns every observation into the Dict of :mod:`sb3_rgr.layout` (absent features become
zeros, landmarks fill the layout's optional landmark table, entries the layout has no place for are dropped).
The learning team are the adapter's agents; every other agent of the wrapped env is driven inside the adapter by
a fixed policy. The adapter also supplies the ``team`` key
and flags time-limit truncations as ``TimeLimit.truncated`` for SB3. Through SuperSuit it gives a
VecEnv that :class:`~sb3_rgr.rgr_ppo.RGRPPO` trains on (:func:`supersuit_vec_env`).

:func:`simple_tag_adapter` applies it to mpe2's ``simple_tag`` (``simple_tag_v4`` of mpe2 1.2, else
``simple_tag_v3`` of mpe2 1.1; :func:`simple_tag_module`): the adversaries learn, the good agents (the
opponents) flee by a scripted rule or move at random; its obstacles are the landmarks (or dropped, for a run
without them). :func:`chase_actions` (:func:`chase_policy` on the flat observation) is the scripted adversary team
a learned one is measured against: every adversary moves straight at the nearest good agent.
"""

from __future__ import annotations

import importlib
import importlib.util
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv
from stable_baselines3.common.vec_env import VecEnv, VecMonitor

from sb3_rgr import layout

# Direction of each discrete MPE move: no-op, -x, +x, -y, +y (the tasks of envs/ use the same).
MOVES = np.array([[0.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])

OtherPolicy = Callable[[str, np.ndarray, np.random.Generator], Any]

SIMPLE_TAG_MODULES = ("mpe2.simple_tag_v4", "mpe2.simple_tag_v3")
"""The versions of simple_tag the adapter knows, newest first: mpe2 1.2 ships only v4, mpe2 1.1 only v3. Under
full observability (the adapter's case) v4's observation is v3's; v4 adds partial-observability arguments
(``radius``, ``knn_mode``) and ends an episode won on its last cycle as terminated, not truncated."""
PARTIAL_OBSERVABILITY = ("num_agent_neighbors", "num_landmark_neighbors", "radius")


@dataclass(frozen=True)
class FlatLayout:
    """Where the entities sit in a flat observation: each entry is the start index of a 2-vector
    (``x, y``), or ``None`` when the env does not observe it (it becomes zeros).

    :param self_pos: the agent's own position (world frame)
    :param self_vel: the agent's own velocity
    :param allies_pos: each teammate's position relative to the agent, teammates in agent-index order
        with the agent itself left out (the layout's convention)
    :param allies_vel: each teammate's velocity (same order; ``None`` entries allowed)
    :param opponents_pos: each opponent's position relative to the agent
    :param opponents_vel: each opponent's velocity
    :param landmarks_pos: each static entity's position relative to the agent, in a fixed order (empty: the
        observation gets no landmark table)
    """

    self_pos: int
    self_vel: int | None
    allies_pos: Sequence[int]
    allies_vel: Sequence[int | None]
    opponents_pos: Sequence[int]
    opponents_vel: Sequence[int | None]
    landmarks_pos: Sequence[int] = ()

    def __post_init__(self) -> None:
        if len(self.allies_vel) != len(self.allies_pos) or len(self.opponents_vel) != len(self.opponents_pos):
            raise ValueError("every teammate and opponent needs a velocity entry (None if unobserved)")
        if not self.opponents_pos:
            raise ValueError("the layout needs at least one opponent slot")

    @property
    def sizes(self) -> tuple[int, int]:
        """``(N, M)``"""
        return len(self.allies_pos) + 1, len(self.opponents_pos)

    def gather_index(self, obs_dim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Index arrays into the flat observation with a zero appended at ``obs_dim``.

        :return: self ``(4,)``, allies ``(N - 1, 4)``, opponents ``(M, 4)``
        """

        def pair(start: int | None) -> list[int]:
            return [obs_dim, obs_dim] if start is None else [start, start + 1]

        def rows(pos: Sequence[int], vel: Sequence[int | None]) -> np.ndarray:
            return np.array([pair(p) + pair(v) for p, v in zip(pos, vel)], dtype=np.int64).reshape(len(pos), 4)

        own = np.array(pair(self.self_pos) + pair(self.self_vel), dtype=np.int64)
        return own, rows(self.allies_pos, self.allies_vel), rows(self.opponents_pos, self.opponents_vel)

    def landmark_index(self) -> np.ndarray:
        """Index array of the landmarks' relative positions in the flat observation, ``(L, 2)``."""
        return np.array([[p, p + 1] for p in self.landmarks_pos], dtype=np.int64).reshape(len(self.landmarks_pos), 2)


def random_policy(action_space: spaces.Space) -> OtherPolicy:
    """Uniformly random actions, drawn from the adapter's generator (so seeded runs repeat)."""

    def act(agent: str, obs: np.ndarray, rng: np.random.Generator) -> Any:
        if isinstance(action_space, spaces.Discrete):
            return int(action_space.start + rng.integers(action_space.n))
        return rng.uniform(action_space.low, action_space.high).astype(action_space.dtype)

    return act


class FlatLayoutAdapter(ParallelEnv):
    """A PettingZoo ParallelEnv of the learning team, in the entity layout, over a flat-obs env.

    :param env: the wrapped ParallelEnv
    :param learners: names of the learning agents (the team, in agent-index order)
    :param flat_layout: the :class:`FlatLayout` of every learner's observation
    :param other_policy: ``(name, flat_obs, rng) -> action`` for every agent not in ``learners``
        (default: uniformly random)
    :param opponents_alive: optional ``(env) -> (M,)`` bool array of the opponents still in play; by
        default every opponent is always alive
    """

    def __init__(
        self,
        env: ParallelEnv,
        learners: Sequence[str],
        flat_layout: FlatLayout,
        other_policy: OtherPolicy | None = None,
        opponents_alive: Callable[[ParallelEnv], np.ndarray] | None = None,
    ):
        self.env = env
        self.possible_agents = list(learners)
        missing = set(self.possible_agents) - set(env.possible_agents)
        if missing:
            raise ValueError(f"learners {sorted(missing)} are not agents of the wrapped env")
        if len(self.possible_agents) != flat_layout.sizes[0]:
            raise ValueError(f"{len(learners)} learners but the layout declares a team of {flat_layout.sizes[0]}")
        self.others = [a for a in env.possible_agents if a not in self.possible_agents]
        self.agents: list[str] = []
        self.flat_layout = flat_layout
        self.opponents_alive = opponents_alive
        metadata = dict(getattr(env, "metadata", {}))
        self.metadata = {**metadata, "name": f"layout_{metadata.get('name', 'env')}"}
        self.render_mode = getattr(env.unwrapped, "render_mode", None)
        obs_dim = int(np.prod(env.observation_space(self.possible_agents[0]).shape))
        self._index = flat_layout.gather_index(obs_dim)
        self._landmark_index = flat_layout.landmark_index()
        self._space = layout.make_space(*flat_layout.sizes, n_landmarks=len(self._landmark_index))
        self._other_policy = other_policy or {}
        self._default_policies = {a: random_policy(env.action_space(a)) for a in self.others}
        self._rng = np.random.default_rng()
        self._seeded = False
        self._team = np.zeros(2, dtype=np.float32)
        self._other_obs: dict[str, np.ndarray] = {}

    def observation_space(self, agent: str) -> spaces.Dict:
        return self._space

    def action_space(self, agent: str) -> spaces.Space:
        return self.env.action_space(agent)

    def _convert(self, flat: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
        own_idx, ally_idx, opp_idx = self._index
        n_allies, n_opp = len(ally_idx), len(opp_idx)
        alive = np.ones(n_opp, dtype=np.float32)
        if self.opponents_alive is not None:
            alive = np.asarray(self.opponents_alive(self.env), dtype=np.float32)
        out = {}
        for agent in self.possible_agents:
            if agent not in flat:
                continue
            x = np.append(np.asarray(flat[agent], dtype=np.float32).ravel(), np.float32(0.0))
            allies = x[ally_idx].reshape(n_allies, 4)
            opponents = x[opp_idx]
            out[agent] = {
                layout.SELF: x[own_idx],
                layout.ALLIES: layout.entity_rows(allies[:, :2], allies[:, 2:]),
                layout.ALLIES_MASK: np.ones(n_allies, dtype=np.float32),
                layout.OPPONENTS: layout.entity_rows(opponents[:, :2], opponents[:, 2:], alive),
                layout.OPPONENTS_MASK: alive.copy(),
                layout.TEAM: self._team.copy(),
            }
            if len(self._landmark_index):
                rel = x[self._landmark_index]
                out[agent][layout.LANDMARKS] = layout.entity_rows(rel, np.zeros_like(rel))
                out[agent][layout.LANDMARKS_MASK] = np.ones(len(rel), dtype=np.float32)
        return out

    def reset(self, seed: int | None = None, options: dict | None = None):
        # SuperSuit copies the env by pickling, so unseeded copies would replay one RNG stream; the
        # first unseeded reset draws fresh entropy to give every copy its own.
        if seed is None and not self._seeded:
            seed = int(np.random.SeedSequence().generate_state(1)[0])
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            self._seeded = True
        flat, infos = self.env.reset(seed=None if seed is None else int(self._rng.integers(2**31)), options=options)
        self._team = np.array([self._rng.integers(layout.TEAM_KEY_RANGE), 0.0], dtype=np.float32)
        self._other_obs = {a: flat[a] for a in self.others if a in flat}
        self.agents = [a for a in self.possible_agents if a in self.env.agents]
        return self._convert(flat), {a: infos.get(a, {}) for a in self.agents}

    def step(self, actions: dict[str, Any]):
        joint = dict(actions)
        for agent, obs in self._other_obs.items():
            if agent in self.env.agents:
                policy = self._other_policy.get(agent, self._default_policies[agent])
                joint[agent] = policy(agent, obs, self._rng)
        flat, rewards, terms, truncs, infos = self.env.step(joint)
        self._team = np.array([self._team[0], self._team[1] + 1.0], dtype=np.float32)
        self._other_obs = {a: flat[a] for a in self.others if a in flat}
        learners = [a for a in self.possible_agents if a in flat]
        out_infos = {}
        for agent in learners:
            info = dict(infos.get(agent, {}))
            if truncs.get(agent, False) or terms.get(agent, False):
                info["TimeLimit.truncated"] = bool(truncs.get(agent, False) and not terms.get(agent, False))
            out_infos[agent] = info
        self.agents = [a for a in self.possible_agents if a in self.env.agents]
        return (
            self._convert(flat),
            {a: rewards.get(a, 0.0) for a in learners},
            {a: terms.get(a, False) for a in learners},
            {a: truncs.get(a, False) for a in learners},
            out_infos,
        )

    def render(self):
        return self.env.render()

    def close(self):
        self.env.close()


def simple_tag_module() -> ModuleType:
    """The installed mpe2's simple_tag module, the newest of :data:`SIMPLE_TAG_MODULES` that it has."""
    if importlib.util.find_spec("mpe2") is None:
        raise ImportError("simple_tag_adapter needs mpe2: pip install 'sb3-rgr[mpe]'")
    for name in SIMPLE_TAG_MODULES:
        if importlib.util.find_spec(name) is not None:
            return importlib.import_module(name)
    raise ImportError(f"the installed mpe2 has none of {', '.join(SIMPLE_TAG_MODULES)}; the adapter covers mpe2 "
                      "1.1 and 1.2")


def simple_tag_layout(
    num_good: int = 1, num_adversaries: int = 3, num_obstacles: int = 2, landmarks: bool = True
) -> FlatLayout:
    """The :class:`FlatLayout` of an adversary's observation in mpe2's simple_tag (v3 and v4, full observability).

    An adversary sees ``[self_vel, self_pos, landmark_rel_pos * L, other_agent_rel_pos * (A - 1 + G),
    good_agent_vel * G]``, other agents in world order (adversaries, then good agents) without itself.
    Teammates' velocities are not observed (zeros). The ``L = num_obstacles`` obstacles are the landmarks (static:
    velocity zero) with ``landmarks=True``; with ``False`` they are dropped.
    """
    others = 4 + 2 * num_obstacles
    good_vel = others + 2 * (num_adversaries - 1 + num_good)
    return FlatLayout(
        self_pos=2,
        self_vel=0,
        allies_pos=[others + 2 * j for j in range(num_adversaries - 1)],
        allies_vel=[None] * (num_adversaries - 1),
        opponents_pos=[others + 2 * (num_adversaries - 1 + g) for g in range(num_good)],
        opponents_vel=[good_vel + 2 * g for g in range(num_good)],
        landmarks_pos=[4 + 2 * k for k in range(num_obstacles)] if landmarks else [],
    )


def flee_policy(num_good: int, num_adversaries: int, num_obstacles: int) -> OtherPolicy:
    """Scripted good agent of simple_tag: run from the nearest adversary, pulled back toward the centre
    near the border (where simple_tag penalises it). Reads a good agent's own flat observation
    ``[self_vel, self_pos, landmarks, other_agent_rel_pos (adversaries first), good_vel]``."""
    others = 4 + 2 * num_obstacles

    def act(agent: str, obs: np.ndarray, rng: np.random.Generator) -> int:
        pos = obs[2:4]
        adversaries = obs[others : others + 2 * num_adversaries].reshape(num_adversaries, 2)
        nearest = adversaries[np.argmin(np.linalg.norm(adversaries, axis=1))]
        away = -nearest / (np.linalg.norm(nearest) + 1e-6)
        desired = away - np.clip(np.abs(pos) - 0.7, 0.0, None) * np.sign(pos) * 5.0
        return int(np.argmax(MOVES[1:] @ desired) + 1)

    return act


def _move_toward(direction: np.ndarray) -> np.ndarray:
    """The discrete MPE move (1-4) most aligned with each ``(..., 2)`` direction (ties: the first of -x, +x, -y,
    +y). The moves are axis-aligned, so this steps along the larger component of the direction."""
    return np.argmax(np.asarray(direction) @ MOVES[1:].T, axis=-1) + 1


def chase_policy(num_good: int, num_adversaries: int, num_obstacles: int) -> OtherPolicy:
    """Scripted adversary of simple_tag: move straight at the nearest good agent (obstacles ignored). Reads an
    adversary's own flat observation ``[self_vel, self_pos, landmarks, other_agent_rel_pos (adversaries without
    itself, then good agents), good_vel]``; :func:`chase_actions` is the same rule on the entity layout."""
    good = 4 + 2 * num_obstacles + 2 * (num_adversaries - 1)

    def act(agent: str, obs: np.ndarray, rng: np.random.Generator) -> int:
        prey = np.asarray(obs[good : good + 2 * num_good]).reshape(num_good, 2)
        return int(_move_toward(prey[np.argmin(np.linalg.norm(prey, axis=1))]))

    return act


def chase_actions(obs: dict[str, np.ndarray]) -> np.ndarray:
    """The scripted chaser on a batch of entity-layout observations (e.g. a VecEnv's): every row moves straight at
    its nearest alive opponent (no-op when none is alive). The baseline a learned simple_tag team must beat.

    :param obs: the layout's Dict with a leading batch axis (``opponents`` ``(B, M, F_e)``, ``opponents_mask``
        ``(B, M)``)
    :return: ``(B,)`` discrete actions
    """
    rel = np.asarray(obs[layout.OPPONENTS])[..., layout.POS]
    alive = np.asarray(obs[layout.OPPONENTS_MASK]) > 0
    dist = np.where(alive, np.linalg.norm(rel, axis=-1), np.inf)
    nearest = np.take_along_axis(rel, np.argmin(dist, axis=-1)[:, None, None], axis=1)[:, 0]
    return np.where(alive.any(axis=-1), _move_toward(nearest), 0)


def simple_tag_adapter(
    num_good: int = 1,
    num_adversaries: int = 3,
    num_obstacles: int = 2,
    max_cycles: int = 25,
    prey: str = "flee",
    landmarks: bool = True,
    **kwargs: Any,
) -> FlatLayoutAdapter:
    """mpe2's simple_tag (:func:`simple_tag_module`) with the adversaries as the learning team and the good agents
    scripted.

    :param num_good: good agents (the opponents ``M``)
    :param num_adversaries: adversaries (the team ``N``)
    :param num_obstacles: obstacles (the layout's landmarks; none: no landmark table)
    :param max_cycles: episode length
    :param prey: ``"flee"`` (scripted) or ``"random"``
    :param landmarks: the obstacles fill the landmark table; ``False`` drops them (the same world, observed
        without its obstacles: the comparable run without landmarks)
    :param kwargs: further ``parallel_env`` arguments of the installed version; not the partial-observability
        ones (:data:`PARTIAL_OBSERVABILITY`), which reorder and pad the observation the layout reads
    """
    if prey not in ("flee", "random"):
        raise ValueError(f"prey must be 'flee' or 'random', got {prey!r}")
    partial = [k for k in PARTIAL_OBSERVABILITY if kwargs.get(k) is not None]
    if partial:
        raise ValueError(f"simple_tag_adapter reads the fully observed simple_tag; {partial} would change the "
                         "observation layout (declare your own FlatLayout for it)")
    env = simple_tag_module().parallel_env(
        num_good=num_good,
        num_adversaries=num_adversaries,
        num_obstacles=num_obstacles,
        max_cycles=max_cycles,
        continuous_actions=False,
        **kwargs,
    )
    learners = [f"adversary_{i}" for i in range(num_adversaries)]
    policies = {}
    if prey == "flee":
        flee = flee_policy(num_good, num_adversaries, num_obstacles)
        policies = {f"agent_{g}": flee for g in range(num_good)}
    flat_layout = simple_tag_layout(num_good, num_adversaries, num_obstacles, landmarks)
    return FlatLayoutAdapter(env, learners, flat_layout, policies)


def supersuit_vec_env(env: ParallelEnv, n_envs: int, seed: int | None = None, monitor: bool = True) -> VecEnv:
    """SuperSuit's PettingZoo -> SB3 path: one VecEnv row per agent, team-contiguous.

    :param env: a ParallelEnv of the layout (e.g. a :class:`FlatLayoutAdapter`)
    :param n_envs: copies of the env
    :param seed: seed of the copies (copy ``i`` gets ``seed + i``); ``None`` leaves them unseeded
    :param monitor: wrap in ``VecMonitor`` (episode statistics on the env's reward)
    """
    import supersuit as ss

    from sb3_rgr.rgr_ppo import seed_vec_env

    venv = ss.concat_vec_envs_v1(
        ss.pettingzoo_env_to_vec_env_v1(env), n_envs, num_cpus=0, base_class="stable_baselines3"
    )
    if seed is not None:
        seed_vec_env(venv, seed)
    if not monitor:
        return venv
    with warnings.catch_warnings():
        # SuperSuit's wrapper answers get_attr("render_mode") with nothing; SB3 then warns and uses None.
        warnings.filterwarnings("ignore", message="The `render_mode` attribute is not defined")
        return VecMonitor(venv)

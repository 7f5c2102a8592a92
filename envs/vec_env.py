"""SB3 vectorised environments over the tasks: the batched native backend and the canonical SuperSuit path.

Both give one VecEnv row per agent, team-contiguous (``[env0: agent0..N-1, env1: ...]``), the same seeds
(environment ``e`` gets ``seed + e``) and identical trajectories for the same actions.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecMonitor
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices

from sb3_rgr import layout

from .actions import N_ACTIONS, SCRIPTED, validate_actions
from .parallel_env import AdversarialParallelEnv
from .render import render_frame
from .scripted import greedy_actions
from .tasks import get_task, make_config

BACKENDS = ("native", "supersuit")

SidePolicy = Callable[[dict[str, np.ndarray]], np.ndarray]
"""A policy that plays one side inside the env: a batch of that side's layout observations (every game's rows,
game-contiguous) to one move per row; e.g. :class:`sb3_rgr.frozen.FrozenPolicy`."""


class NativeVecEnv(VecEnv):
    """All environments of a task stepped by one batched call, the rows those of the side that learns.

    By default the rows are the task's team (predators, defenders) and the opponents follow their scripted rule.
    ``learner`` names the side whose agents are the rows (``"prey"``, ``"attackers"``: ``n_envs * n_opponents``
    rows, observations of :meth:`~envs.core.BatchedTask.observe_opponents`, rewards ``opponent_reward``);
    ``opponent_policy`` plays the other side, inside the step and batched over every game (``None``: the scripted
    rule, the prey's repulsion or the attackers' velocity obstacles, or for the team the greedy pursuit of
    :func:`envs.scripted.greedy_actions`).

    Every row's info holds the game's ``captures`` and ``opponents_alive`` (the task's opponents, whichever side
    learns) and, when an episode ends, ``is_success``: the learner's side won (the team: every opponent removed; the
    prey: one survives the time limit; the attackers: one reached the base). With the opponents as learners every
    info also holds ``in_play``: ``False`` for a removed opponent until its game resets; its observation and reward
    are zero (:class:`sb3_rgr.RGRPPO` leaves such rows out of its losses).

    :param task: task name
    :param n_envs: number of environments (games)
    :param render_mode: ``None`` or ``"rgb_array"`` (``render()`` draws environment 0)
    :param learner: the side of the rows, one of the task's ``sides`` (``None``: the team)
    :param opponent_policy: plays the other side (``None``: its scripted rule)
    :param options: task options
    """

    def __init__(self, task: str, n_envs: int, render_mode: str | None = None, learner: str | None = None,
                 opponent_policy: SidePolicy | None = None, **options) -> None:
        spec = get_task(task)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.learner = spec.sides[0] if learner is None else learner
        env_name = spec.side_env_name(self.learner)  # raises for a side the task does not have
        self.config = make_config(task, **options)
        self.task = spec.task_cls(self.config, n_envs)
        self.team_learns = self.learner == spec.sides[0]
        self.opponent_policy = opponent_policy
        n, m = self.config.n_agents, self.config.n_opponents
        self.n_envs, self.n_agents = self.task.n_envs, (n if self.team_learns else m)
        if self.config.identities and not self.team_learns:
            raise ValueError("observed_allies / observed_opponents shape the team's observation; the "
                             f"{self.learner} observe every entity")
        obs_space = layout.make_space(
            self.n_agents, m if self.team_learns else n, self_dim=self.task.self_dim, entity_dim=self.task.entity_dim,
            **self.config.table_rows(),
        )
        self.render_mode = render_mode
        super().__init__(self.n_envs * self.n_agents, obs_space, spaces.Discrete(N_ACTIONS))
        # The versioned env name of the rows' side: RGRPPO saves it, so a bare model file names its task and side.
        self.metadata = {**self.metadata, "name": env_name}
        self._task_name = spec.name
        self._actions: np.ndarray | None = None
        self._pending = False
        self._game_seeds: list[int | None] = [None] * self.n_envs

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed environment ``e`` with ``seed + e`` at the next ``reset()``."""
        if seed is None:
            seed = int(np.random.default_rng().integers(np.iinfo(np.uint32).max))
        self._game_seeds = [seed + e for e in range(self.n_envs)]
        return self._game_seeds

    def reset(self):
        for e, s in enumerate(self._game_seeds):
            if s is not None:
                self.task.seed(e, s)
        self._game_seeds = [None] * self.n_envs
        self.task.reset(np.arange(self.n_envs))
        self._new_games(np.arange(self.n_envs))
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self.observe()

    def observe(self, envs: np.ndarray | slice = slice(None)) -> dict[str, np.ndarray]:
        """The learner's observations of the given games (rows game-contiguous), as ``reset`` and ``step`` give them."""
        return self.task.observe(envs) if self.team_learns else self.task.observe_opponents(envs)

    def step_games(self, actions: np.ndarray | None) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """One step of every game with the learner's ``actions`` ``(E, rows)``, without the automatic reset of
        ``step``: the task's step arrays (:meth:`~envs.core.BatchedTask.step`), the learner's rewards ``(E, rows)``
        and its side's wins ``(E,)``. ``actions=None`` lets the opponents' rows follow their scripted rule (a
        reference from their side)."""
        if self.team_learns:
            moves = None
            if self.opponent_policy is not None:
                moves = self._other_side(self.opponent_policy(self.task.observe_opponents()), self.config.n_opponents)
            out = self.task.step(actions, moves)
            return out, out["reward"], out["success"]
        team_obs = self.task.observe()
        shape = (self.n_envs, self.config.n_agents)
        if self.opponent_policy is None:
            team = greedy_actions(team_obs, self._task_name).reshape(shape)
        else:
            team = self._other_side(self.opponent_policy(team_obs), self.config.n_agents)
            scripted = team == SCRIPTED
            if scripted.any():  # the team's scripted rule is the greedy pursuit
                team = np.where(scripted, greedy_actions(team_obs, self._task_name).reshape(shape), team)
        out = self.task.step(team, actions)
        return out, out["opponent_reward"], out["opponent_success"]

    def _other_side(self, moves: np.ndarray, rows_per_game: int) -> np.ndarray:
        """The other side's ``moves`` (one per row of its observations, :data:`~envs.actions.SCRIPTED` allowed) as
        the task's ``(E, rows_per_game)``."""
        try:
            return validate_actions(moves, self.n_envs * rows_per_game, allow_scripted=True).reshape(
                self.n_envs, rows_per_game)
        except ValueError as err:
            raise ValueError(f"opponent_policy: {err}") from None

    def _new_games(self, games: np.ndarray) -> None:
        """Tell an opponent policy that draws per game (an :class:`~envs.pool.OpponentPool`) which games start."""
        reset_games = getattr(self.opponent_policy, "reset_games", None)
        if reset_games is not None:
            reset_games(games, self.n_envs)

    def step_async(self, actions: np.ndarray | None) -> None:
        """Take the rows' moves; ``None`` lets the opponents' rows follow their scripted rule (their side only)."""
        if actions is None and self.team_learns:
            raise ValueError("actions=None (the scripted rule) is for the opponents' rows; the team's need moves")
        self._actions = None if actions is None else validate_actions(actions, self.num_envs).reshape(
            self.n_envs, self.n_agents)
        self._pending = True

    def step_wait(self):
        if not self._pending:
            raise RuntimeError("step_wait() without step_async()")
        out, reward, win = self.step_games(self._actions)
        self._actions, self._pending = None, False
        obs = self.observe()
        N = self.n_agents
        done = out["terminated"] | out["truncated"]
        rows = zip(out["alive"].tolist(), out["captures"].tolist(), win.tolist())
        games = [{"opponents_alive": a, "captures": c, "success": s} for a, c, s in rows]
        # One dict per row (callers may write into them); copying a game's dict is cheaper than building it anew.
        infos = [info.copy() for info in games for _ in range(N)]
        ended = np.flatnonzero(done)
        if ended.size:
            every = ended.size == self.n_envs  # common: episodes started together time out together
            rows_idx = (ended[:, None] * N + np.arange(N)).ravel()
            # Every game ended: the observation itself becomes the terminal one and a fresh one is returned.
            last = obs if every else {k: v[rows_idx] for k, v in obs.items()}
            # list() makes the per-row views in C, several times faster than indexing row by row.
            terminal = zip(*(list(v) for v in last.values()))
            cut = np.repeat(out["truncated"][ended], N)
            if not self.team_learns:  # a removed opponent's own episode ended at its removal, not at the time-out
                cut &= self.task.alive[ended].reshape(-1)
            flags = zip(cut.tolist(), np.repeat(win[ended], N).tolist())
            keys = list(obs)
            for r, values, (truncated, success) in zip(rows_idx.tolist(), terminal, flags):
                info = infos[r]
                info["terminal_observation"] = dict(zip(keys, values))
                info["TimeLimit.truncated"] = truncated
                info["is_success"] = success
            self.task.reset(ended)
            self._new_games(ended)
            if every:
                obs = self.observe()
            else:
                for k, v in self.observe(ended).items():
                    obs[k][rows_idx] = v
        if not self.team_learns:
            for info, in_play in zip(infos, self.task.alive.reshape(-1).tolist()):
                info["in_play"] = in_play
        return obs, reward.reshape(-1), np.repeat(done, N), infos

    def render(self, mode: str | None = None) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return render_frame(self.task, 0)

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [render_frame(self.task, e) for e in range(self.n_envs)]

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result] * len(self._get_indices(indices))

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False] * len(self._get_indices(indices))


def _supersuit_vec_env(task: str, n_envs: int, render_mode: str | None, **options) -> VecEnv:
    """``pettingzoo_env_to_vec_env_v1`` + ``concat_vec_envs_v1``, with SuperSuit's SB3 wrapper fixed."""
    import supersuit as ss
    from supersuit.vector.sb3_vector_wrapper import SB3VecEnvWrapper

    class _FixedSB3VecEnvWrapper(SB3VecEnvWrapper):
        """SuperSuit's SB3 wrapper, fixed: seeds reach every copy, timeouts are flagged as truncations."""

        def seed(self, seed: int | None = None) -> Sequence[int | None]:
            # ConcatVecEnv has no seed(); it seeds copy i with seed + i inside reset(seed).
            self._pending_seed = seed
            return [None if seed is None else seed + e for e in range(n_envs)]

        def reset(self, seed: int | None = None, options: dict | None = None):
            seed = getattr(self, "_pending_seed", None) if seed is None else seed
            self._pending_seed = None
            observations, self.reset_infos = self.venv.reset(seed=seed, options=options)
            return observations

        def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
            if attr_name == "render_mode":  # ConcatVecEnv has no get_attr
                return [self.render_mode] * self.num_envs
            return super().get_attr(attr_name, indices)

        def step_wait(self):
            observations, rewards, terminations, truncations, infos = self.venv.step_wait()
            dones = (terminations | truncations).astype(bool)
            for i in np.flatnonzero(dones).tolist():
                infos[i]["TimeLimit.truncated"] = bool(truncations[i] and not terminations[i])
                infos[i]["is_success"] = bool(infos[i].get("success", False))
            return observations, rewards, dones, infos

    par = AdversarialParallelEnv(task, render_mode=render_mode, **options)
    markov = ss.pettingzoo_env_to_vec_env_v1(par)
    concat = ss.concat_vec_envs_v1(markov, n_envs, num_cpus=0, base_class="gymnasium")
    wrapped = _FixedSB3VecEnvWrapper(concat)
    wrapped.metadata = dict(par.metadata)  # SuperSuit's wrapper has none; the env's carries its versioned name
    return wrapped


def make_vec_env(
    task: str,
    n_envs: int,
    n_agents: int | None = None,
    n_opponents: int | None = None,
    seed: int | None = 0,
    backend: str = "native",
    render_mode: str | None = None,
    monitor: bool = True,
    learner: str | None = None,
    opponent_policy: SidePolicy | None = None,
    **options,
) -> VecEnv:
    """The SB3 VecEnv of ``n_envs`` copies of ``task``, one row per agent, team-contiguous.

    :param task: ``"predator-prey"`` or ``"defender-attacker"``
    :param n_envs: number of environments (games)
    :param n_agents: team size (task default when ``None``)
    :param n_opponents: number of opponents (task default when ``None``)
    :param seed: environment ``e`` is seeded with ``seed + e`` at the first reset (``None``: random seeds)
    :param backend: ``"native"`` (one batched step for all environments) or ``"supersuit"`` (the canonical
        PettingZoo -> SuperSuit path)
    :param render_mode: ``None`` or ``"rgb_array"``
    :param monitor: wrap in ``VecMonitor`` (episode return/length in ``infos[i]["episode"]``)
    :param learner: the side whose agents are the rows (``None``: the team; ``"prey"`` / ``"attackers"``: the
        opponents, native backend only), see :class:`NativeVecEnv`
    :param opponent_policy: plays the other side inside the env (``None``: its scripted rule; native backend only)
    :param options: task options, see :mod:`envs.config`
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {BACKENDS}")
    if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
        raise ValueError(f"n_envs must be an integer >= 1, got {n_envs!r}")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
        raise ValueError(f"seed must be a non-negative integer or None, got {seed!r}")
    sizes = {"n_agents": n_agents, "n_opponents": n_opponents}
    options.update({k: v for k, v in sizes.items() if v is not None})
    if backend == "native":
        venv: VecEnv = NativeVecEnv(task, int(n_envs), render_mode=render_mode, learner=learner,
                                    opponent_policy=opponent_policy, **options)
    else:
        spec = get_task(task)
        if learner not in (None, spec.sides[0]) or opponent_policy is not None:
            raise ValueError("the supersuit backend plays the team against the scripted opponents; a learning "
                             "opponent side or an opponent policy needs backend='native'")
        venv = _supersuit_vec_env(task, int(n_envs), render_mode, **options)
    venv.seed(seed)
    return VecMonitor(venv) if monitor else venv

"""The batched simulation core shared by both tasks.

State lives in arrays shaped ``(n_envs, n_entities, 2)``; a step advances every environment at once. Each
environment owns a ``np.random.Generator`` used only when it is reset (spawning and the team key), so an
environment of a batch replays exactly what a single environment seeded the same way does.
"""

from __future__ import annotations

import numpy as np

from sb3_rgr import layout

from .actions import SCRIPTED, validate_actions
from .config import TaskConfig
from .physics import MOVES, integrate, pair_table


def _states(pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
    """Float32 rows ``(E * K, 4)`` of float64 positions and velocities ``(E, K, 2)``."""
    out = np.empty((pos.shape[0] * pos.shape[1], 4), np.float32)
    # (x, y) pairs as complex items: a cast copy of E * K items rather than of E * K trailing axes of 2.
    pairs = out.view(np.complex64)
    pairs[:, 0] = np.ascontiguousarray(pos).view(np.complex128).reshape(-1)
    pairs[:, 1] = np.ascontiguousarray(vel).view(np.complex128).reshape(-1)
    return out


def _team_distances(pos: np.ndarray) -> np.ndarray:
    """Squared distances ``(E, N, N)`` between the members of each team ``(E, N, 2)``, ``inf`` from a member to
    itself: they order the teammates as the distances do."""
    # Coordinate by coordinate (numpy's arithmetic over a trailing axis of 2 is several times slower), in float32: the
    # differences are then those of the observation's rows, which the policies' own nearest-first selection reads.
    x, y = pos[..., 0].astype(np.float32), pos[..., 1].astype(np.float32)
    dx = x[:, :, None] - x[:, None, :]
    dist = dx * dx
    dx = np.subtract(y[:, :, None], y[:, None, :], out=dx)
    dist += dx * dx
    dist[:, np.arange(pos.shape[1]), np.arange(pos.shape[1])] = np.inf
    return dist


def _nearest(dist: np.ndarray, k: int) -> np.ndarray:
    """Indices ``(..., k)`` of the ``k`` smallest entries of ``dist`` ``(..., K)`` along the last axis, smallest first
    (``inf`` entries last: absent entities)."""
    if k < dist.shape[-1]:
        picked = np.argpartition(dist, k - 1, axis=-1)[..., :k]
        order = np.argsort(np.take_along_axis(dist, picked, axis=-1), axis=-1, kind="stable")
        return np.take_along_axis(picked, order, axis=-1)
    return np.argsort(dist, axis=-1, kind="stable")


class BatchedTask:
    """Base class of a batched adversarial particle task.

    Subclasses provide ``_spawn`` (initial positions of one environment), ``_opponent_accel`` (the scripted
    opponents' policy, batched) and may add events in ``_failure``. The opponents may instead be a learner:
    :meth:`observe_opponents` gives their observations, ``step(actions, opponent_actions)`` takes their moves and
    every step returns their reward (``opponent_reward``).

    :param config: the task configuration
    :param n_envs: number of environments stepped together
    """

    entity_extras = 0
    """Task columns after the layout's entity columns (see :meth:`_entity_extras`)."""
    opponents_win_time_outs = True
    """Whether a time-out is the opponents' win (prey that survive) or a draw (attackers that missed the base)."""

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
        # Accelerations of the moves, one complex128 (x, y) item each: gathering 16-byte items is fast in numpy.
        self._moves = (MOVES * config.agent_accel).view(np.complex128).reshape(-1)
        self._opponent_moves = (MOVES * config.opponent_accel).view(np.complex128).reshape(-1)
        # The opponents' side of the observation tables: for opponent j its fellow opponents (j removed) and every
        # agent, as flat rows of the (E * M, 4) and (E * N, 4) state tables.
        self._mate_idx = np.array([[j for j in range(M) if j != i] for i in range(M)], dtype=np.int64).reshape(M, M - 1)
        self._mate_rows = (np.arange(E)[:, None, None] * M + self._mate_idx[None]).ravel()
        self._agent_rows = np.repeat(np.arange(E * N).reshape(E, 1, N), M, axis=1).ravel()
        self._pair_cache: tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]] | None = None

    def seed(self, env: int, seed: int | None) -> None:
        """Give environment ``env`` a fresh generator seeded with ``seed``."""
        self.rngs[env] = np.random.default_rng(seed)

    def reset(self, envs: np.ndarray | list[int]) -> None:
        """Start new episodes in the given (distinct) environments, one generator draw sequence each."""
        envs = np.asarray(envs, dtype=np.int64).reshape(-1)
        rngs = [self.rngs[e] for e in envs.tolist()]
        # Every environment draws its key before its spawn, as a lone environment does.
        self.team_key[envs] = [rng.integers(layout.TEAM_KEY_RANGE) for rng in rngs]
        self.agent_pos[envs], self.opp_pos[envs] = self._spawn_many(rngs)
        self.agent_vel[envs] = 0.0
        self.opp_vel[envs] = 0.0
        self.alive[envs] = True
        self.t[envs] = 0

    def _spawn_many(self, rngs: list[np.random.Generator]) -> tuple[np.ndarray, np.ndarray]:
        """Initial positions ``(K, N, 2)`` and ``(K, M, 2)`` of ``K`` environments, one generator each; a task may
        batch the work as long as each generator sees the draws :meth:`_spawn` makes."""
        spawns = [self._spawn(rng) for rng in rngs]
        return np.array([a for a, _ in spawns]).reshape(-1, self.n_agents, 2), np.array(
            [o for _, o in spawns]).reshape(-1, self.n_opponents, 2)

    def step(self, actions: np.ndarray, opponent_actions: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Advance every environment by one step.

        :param actions: discrete moves of the agents, shape ``(E, N)``, already validated
        :param opponent_actions: ``None`` for the scripted opponents, or the discrete moves of learned ones, an
            integer array ``(E, M)`` of values in ``[0, 5)``: the agents' :data:`~envs.physics.MOVES` scaled by
            ``opponent_accel``, capped at ``opponent_max_speed``; a removed opponent's move is ignored, and an
            opponent given :data:`~envs.actions.SCRIPTED` follows the scripted rule. Any other shape or value
            raises ``ValueError``
        :return: ``reward`` per agent ``(E, N)`` (see :attr:`TaskConfig.reward`), ``opponent_reward`` per opponent
            ``(E, M)`` (:meth:`opponent_outcomes` plus the opposite of the team shaping, 0 for an opponent removed
            before this step) and per-environment arrays ``terminated``, ``truncated``, ``success`` (the team won),
            ``failure`` (the task failed for the team: an attacker at the base), ``opponent_success`` (the opponents
            won: ``failure``, or a time-out where :attr:`opponents_win_time_outs`), ``captures`` (opponents removed this
            step) and ``alive`` (opponents left)
        """
        cfg = self.config
        individual = cfg.reward == "individual"
        # Validated before anything moves, so that a bad call leaves the state as it was.
        learned = None if opponent_actions is None else self._learned_opponent_accel(opponent_actions)
        if individual:
            phi_before = self._potential(self._pairs()[2], self.alive)
        # Removed opponents keep their last position but never move again.
        opp_accel = (self._opponent_accel() if learned is None else learned) * self.alive[..., None]
        integrate(
            self.agent_pos, self.agent_vel, self._moves.take(actions).view(np.float64).reshape(self.agent_pos.shape),
            dt=cfg.dt, damping=cfg.damping, max_speed=cfg.agent_max_speed, wall=cfg.arena_half_size - cfg.agent_size,
        )
        integrate(
            self.opp_pos, self.opp_vel, opp_accel, dt=cfg.dt, damping=cfg.damping,
            max_speed=cfg.opponent_max_speed, wall=cfg.arena_half_size - cfg.opponent_size,
        )

        dist = self._pairs()[2]  # (N, M, E), also the next step's table
        if individual:
            # (E, N, M) for the credit sums below, whose rounding depends on the layout.
            touching = np.ascontiguousarray((dist < self._catch_dist).transpose(2, 0, 1)) & self.alive[:, None, :]
        # Every opponent's nearest agent decides both its capture and the team shaping.
        nearest = np.ascontiguousarray(dist.min(axis=0).T)  # (E, M)
        caught = (nearest < self._catch_dist) & self.alive
        playing = self.alive.copy()  # an opponent caught now still takes this step's reward, its capture's cost
        self.alive &= ~caught
        self.opp_vel[caught] = 0.0
        captures = caught.sum(axis=1)
        n_alive = self.alive.sum(axis=1)

        failure = self._failure()
        success = (n_alive == 0) & ~failure
        self.t += 1
        terminated = success | failure
        truncated = (self.t >= cfg.max_cycles) & ~terminated

        outcome = cfg.success_reward * success - self._failure_penalty() * failure  # (E,)
        shaping = np.where(self.alive, nearest, 0.0).sum(axis=1) / np.maximum(n_alive, 1)
        team = cfg.capture_reward * captures + outcome - cfg.distance_coef * shaping
        if individual:
            # The potential ends at 0 when the task ends (success or failure, not a timeout): an agent far from the
            # prey when time runs out keeps its shortfall instead of being paid 10 x distance for it.
            phi_after = np.where((success | failure)[:, None], 0.0, self._potential(dist, self.alive))
            # Each removed opponent's credit goes to the agents touching it, split evenly.
            credit = (touching / np.maximum(touching.sum(axis=1, keepdims=True), 1)).sum(axis=2)  # (E, N)
            reward = (
                cfg.shaping_gamma * phi_after - phi_before + cfg.capture_reward * credit + outcome[:, None]
            )
        else:
            reward = np.repeat(team[:, None], self.n_agents, axis=1)
        return {
            "reward": reward.astype(np.float32),
            # Zero-sum with the team reward: the opponents share its opposite, as one side.
            "opponent_reward": np.where(playing, -team[:, None], 0.0).astype(np.float32),
            "terminated": terminated,
            "truncated": truncated,
            "success": success,
            "failure": failure,
            "opponent_success": failure | (truncated & self.opponents_win_time_outs),
            "captures": captures,
            "alive": n_alive,
        }

    def opponent_outcomes(self) -> dict[str, float]:
        """The opponents' outcome table: what each opponent still in play at a step receives for each event.

        ``capture`` per opponent removed in the step (the removed one included), ``all_caught`` when the last one
        goes, ``base_reached`` when the task fails for the team (defender-attacker: an attacker at the base),
        ``time_out`` at the step limit. Each entry is the opposite of the team's (:attr:`TaskConfig.reward`
        ``"team"``), which makes the game zero-sum; the step adds ``distance_coef`` times the mean, over alive
        opponents, of the distance to the nearest agent (the opposite of the team's shaping).
        """
        cfg = self.config
        return {"capture": -cfg.capture_reward, "all_caught": -cfg.success_reward,
                "base_reached": self._failure_penalty(), "time_out": 0.0}

    def _learned_opponent_accel(self, opponent_actions) -> np.ndarray:
        """Accelerations ``(E, M, 2)`` of the learned opponents' moves, or ``ValueError`` for a bad ``(E, M)`` array."""
        E, M = self.n_envs, self.n_opponents
        arr = np.asarray(opponent_actions)
        if arr.shape != (E, M):
            raise ValueError(f"opponent_actions must have shape (n_envs, n_opponents) = {(E, M)}, got {arr.shape}")
        try:
            moves = validate_actions(arr, E * M, allow_scripted=True)
        except ValueError as err:
            raise ValueError(f"opponent_actions: {err}") from None
        scripted = moves == SCRIPTED
        accel = self._opponent_moves.take(np.where(scripted, 0, moves)).view(np.float64).reshape(E, M, 2)
        if scripted.any():
            accel = np.where(scripted.reshape(E, M, 1), self._opponent_accel(), accel)
        return accel

    def _pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:func:`~envs.physics.pair_table` of agents to opponents at the current positions, ``(N, M, E)`` each.

        The table of the end of a step is the one the next step starts from (prey steering, potentials), so it is
        kept and reused while the positions are bitwise unchanged (resets and outside writes change them).
        """
        cache = self._pair_cache
        if cache is not None and np.array_equal(cache[0], self.agent_pos) and np.array_equal(cache[1], self.opp_pos):
            return cache[2]
        pairs = pair_table(self.agent_pos, self.opp_pos)
        for table in pairs:  # shared between calls, so nobody may write into it
            table.flags.writeable = False
        self._pair_cache = (self.agent_pos.copy(), self.opp_pos.copy(), pairs)
        return pairs

    def _potential(self, dist: np.ndarray, alive: np.ndarray) -> np.ndarray:
        """``phi`` of every agent ``(E, N)``: minus ``potential_coef`` times its distance to the nearest alive
        opponent, 0 where none is alive; ``dist`` is the ``(N, M, E)`` pair table. With a sensing range the distance
        is capped at the range: the potential is flat where the agent sees no opponent, so that what it cannot see
        neither pays nor costs it."""
        nearest = np.ascontiguousarray(np.where(alive.T, dist, np.inf).min(axis=1).T)
        if self.config.sensing_range is not None:  # inf (none alive) stays inf
            nearest = np.where(np.isfinite(nearest), np.minimum(nearest, self.config.sensing_range), nearest)
        return np.where(np.isfinite(nearest), -self.config.potential_coef * nearest, 0.0)

    def observe(self, envs: np.ndarray | slice = slice(None)) -> dict[str, np.ndarray]:
        """Entity observations of every agent of the given environments, rows team-contiguous.

        :return: the layout's keys, each ``(len(envs) * N, ...)`` float32; entity rows carry the columns of
            :mod:`sb3_rgr.layout` (``entity_dim`` of them); with a sensing range, the teammates and opponents beyond
            it are masked out (rows zero). Every array is new: callers may keep them.
        """
        f32 = np.float32
        E, N = self.n_envs if isinstance(envs, slice) else len(envs), self.n_agents
        own = np.empty((E * N, self.self_dim), f32)
        agents = _states(self.agent_pos[envs], self.agent_vel[envs])  # (E * N, 4)
        own[:, :4] = agents
        self._wall_columns(own, self.agent_pos[envs])
        team = np.stack([self.team_key[envs], self.t[envs].astype(f32)], axis=-1)  # (E, 2)
        tables = self._nearest_tables(envs, agents) if self.config.identities else self._all_tables(envs, agents)
        return {layout.SELF: own, **tables, layout.TEAM: np.repeat(team, N, axis=0)}

    def _all_tables(self, envs: np.ndarray | slice, agents: np.ndarray) -> dict[str, np.ndarray]:
        """The teammates and opponents tables of :meth:`observe` with every entity, in index order.

        :param agents: ``(E * N, 4)`` float32 states of the observing agents
        """
        f32 = np.float32
        E, N, M = len(agents) // self.n_agents, self.n_agents, self.n_opponents
        allies = self._entity_table(agents, self._ally_rows[: E * N * (N - 1)], agents, N - 1)
        opponents = self._entity_table(
            _states(self.opp_pos[envs], self.opp_vel[envs]), self._opp_rows[: E * N * M], agents, M
        )
        if self.entity_extras:
            allies[:, layout.ENTITY_DIM:] = self._entity_extras(self.agent_pos[envs]).reshape(E * N, -1).take(
                self._ally_rows[: E * N * (N - 1)], axis=0)
            opponents[:, layout.ENTITY_DIM:] = self._entity_extras(self.opp_pos[envs]).reshape(E * M, -1).take(
                self._opp_rows[: E * N * M], axis=0)
        mask = np.repeat(self.alive[envs].astype(f32), N, axis=0)  # (E * N, M)
        allies_mask = np.ones((E * N, N - 1), dtype=f32)
        if self.config.sensing_range is not None:
            allies_mask = self._in_range(allies, allies_mask)
            allies[allies_mask.reshape(-1) == 0] = 0.0
            mask = self._in_range(opponents, mask)
        dead = np.flatnonzero(mask == 0)
        if dead.size:
            opponents[dead] = 0.0
        return {
            layout.ALLIES: allies.reshape(E * N, N - 1, self.entity_dim),
            layout.ALLIES_MASK: allies_mask,
            layout.OPPONENTS: opponents.reshape(E * N, M, self.entity_dim),
            layout.OPPONENTS_MASK: mask,
        }

    def _nearest_tables(self, envs: np.ndarray | slice, agents: np.ndarray) -> dict[str, np.ndarray]:
        """The tables of :meth:`observe` with each agent's nearest teammates and alive opponents only
        (``config.observed_rows()`` of each, nearest first) and their identity keys; entities beyond the sensing
        range are masked as in :meth:`_all_tables`.

        The selection works on the world distances of every pair, ``O(N (N + M))`` numbers per game (the opponents'
        are the step's pair table), but only the selected rows are built, so the tables cost ``O(N (K_a + K_o))``.

        :param agents: ``(E * N, 4)`` float32 states of the observing agents
        """
        f32 = np.float32
        E, N, M = len(agents) // self.n_agents, self.n_agents, self.n_opponents
        k_a, k_o = self.config.observed_rows()
        agent_pos = self.agent_pos[envs]
        game = np.arange(E)[:, None, None]
        tables, masks, ids = [], [], []
        for k, dist, count, states, world in (
            (k_a, _team_distances(agent_pos), N, agents, agent_pos),
            (k_o, np.where(self.alive[envs][:, None, :], self._pairs()[2][..., envs].transpose(2, 0, 1), np.inf), M,
             _states(self.opp_pos[envs], self.opp_vel[envs]), self.opp_pos[envs]),
        ):
            picked = _nearest(dist, k)  # (E, N, k) entity indices, nearest first
            rows = (game * count + picked).reshape(-1)
            table = self._entity_table(states, rows, agents, k)
            if self.entity_extras:
                table[:, layout.ENTITY_DIM:] = self._entity_extras(world).reshape(E * count, -1).take(rows, axis=0)
            mask = np.isfinite(np.take_along_axis(dist, picked, axis=-1)).astype(f32).reshape(E * N, k)
            if self.config.sensing_range is not None:
                mask = self._in_range(table, mask)
            table[mask.reshape(-1) == 0] = 0.0
            tables.append(table.reshape(E * N, k, self.entity_dim))
            masks.append(mask)
            ids.append(np.where(mask > 0, picked.reshape(E * N, k), -1).astype(f32))
        return {
            layout.ALLIES: tables[0],
            layout.ALLIES_MASK: masks[0],
            layout.ALLIES_ID: ids[0],
            layout.OPPONENTS: tables[1],
            layout.OPPONENTS_MASK: masks[1],
            layout.OPPONENTS_ID: ids[1],
        }

    def observe_opponents(self, envs: np.ndarray | slice = slice(None)) -> dict[str, np.ndarray]:
        """Entity observations of every opponent of the given environments, from the opponents' side.

        The layout of :meth:`observe` with the roles swapped: ``self`` is the opponent's own state, ``allies`` its
        fellow opponents (``allies_mask`` 0 and the row zero for a removed one), ``opponents`` the agents (mask 1,
        0 beyond the sensing range); entity columns are those the agents see (task extras included). A removed
        opponent's own row is all zero, masks included: it sees nothing. ``team`` is the game's ``(episode key, step)``,
        the same as the agents' and kept for removed opponents, so that the side's rows still group by game.

        :return: the layout's keys, each ``(len(envs) * M, ...)`` float32, rows opponent-contiguous per game
            (``allies`` ``(E * M, M - 1, F_e)``, ``opponents`` ``(E * M, N, F_e)``). Every array is new.
        """
        f32 = np.float32
        E, N, M = self.n_envs if isinstance(envs, slice) else len(envs), self.n_agents, self.n_opponents
        own = np.zeros((E * M, self.self_dim), f32)
        opps = _states(self.opp_pos[envs], self.opp_vel[envs])  # (E * M, 4)
        own[:, :4] = opps
        mate_rows, agent_rows = self._mate_rows[: E * M * (M - 1)], self._agent_rows[: E * M * N]
        mates = self._entity_table(opps, mate_rows, opps, M - 1)
        agents = self._entity_table(_states(self.agent_pos[envs], self.agent_vel[envs]), agent_rows, opps, N)
        if self.entity_extras:
            mates[:, layout.ENTITY_DIM:] = self._entity_extras(self.opp_pos[envs]).reshape(E * M, -1).take(
                mate_rows, axis=0)
            agents[:, layout.ENTITY_DIM:] = self._entity_extras(self.agent_pos[envs]).reshape(E * N, -1).take(
                agent_rows, axis=0)
        alive = self.alive[envs]  # (E, M)
        mate_mask = (alive[:, self._mate_idx] & alive[:, :, None]).astype(f32).reshape(E * M, M - 1)
        observer = alive.reshape(E * M)
        agents_mask = np.repeat(observer.astype(f32)[:, None], N, axis=1)
        if self.config.sensing_range is not None:
            mate_mask = self._in_range(mates, mate_mask)
            agents_mask = self._in_range(agents, agents_mask)
        mates[mate_mask.reshape(-1) == 0] = 0.0
        agents = agents.reshape(E * M, N, self.entity_dim)
        if self.config.sensing_range is not None:
            agents[agents_mask == 0] = 0.0
        self._wall_columns(own, self.opp_pos[envs])
        removed = np.flatnonzero(~observer)
        if removed.size:
            own[removed] = 0.0
            agents[removed] = 0.0
        team = np.stack([self.team_key[envs], self.t[envs].astype(f32)], axis=-1)  # (E, 2)
        return {
            layout.SELF: own,
            layout.ALLIES: mates.reshape(E * M, M - 1, self.entity_dim),
            layout.ALLIES_MASK: mate_mask,
            layout.OPPONENTS: agents,
            layout.OPPONENTS_MASK: agents_mask,
            layout.TEAM: np.repeat(team, M, axis=0),
        }

    def _entity_table(self, states: np.ndarray, rows: np.ndarray, observers: np.ndarray, k: int) -> np.ndarray:
        """Entity rows ``(len(rows), entity_dim)`` of ``states[rows]`` seen by each of ``observers`` in turn.

        :param states: ``(S, 4)`` float32 world positions and velocities of the entities
        :param rows: entity of every output row, ``k`` consecutive rows per observer
        :param observers: ``(len(rows) // k, 4)`` float32 states of the observing agents
        """
        table = np.empty((len(rows), self.entity_dim), np.float32)
        # Position and velocity travel as one 16-byte item: numpy gathers and copies whole items at the cost of a
        # single float, while a trailing axis of 4 (or 7) floats takes its slow path.
        packed = np.ndarray((len(rows),), dtype="V16", buffer=table, strides=(table.strides[0],))
        packed[...] = states.view("V16").reshape(-1).take(rows)
        # Relative positions as complex pairs, for the same reason; the subtraction is exact per component.
        rel = table[:, layout.POS].view(np.complex64)[:, 0]
        rel -= np.repeat(np.ascontiguousarray(observers[:, :2]).view(np.complex64)[:, 0], k)
        return layout.fill_distances(table)

    def _in_range(self, table: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """``mask`` ``(R, K)`` with the entities of the entity rows ``table`` ``(R * K, F_e)`` farther than the
        sensing range set to 0 (the caller zeroes their rows)."""
        seen = table[:, layout.DIST].reshape(mask.shape) <= self.config.sensing_range
        return mask * seen

    def _wall_columns(self, own: np.ndarray, world_pos: np.ndarray) -> None:
        """Write the self rows' wall columns (:attr:`~envs.config.TaskConfig.wall_view`) from the observers' world
        positions ``(E, K, 2)``: the distances to the west, east, south and north walls, clipped at ``wall_view``."""
        clip = self.config.wall_view
        if clip is None:
            return
        a = self.config.arena_half_size
        pos = world_pos.reshape(-1, 2)
        walls = np.stack([pos[:, 0] + a, a - pos[:, 0], pos[:, 1] + a, a - pos[:, 1]], axis=1)
        own[:, 4:8] = np.minimum(walls, clip)

    @property
    def self_dim(self) -> int:
        """Columns of the self row: position and velocity, then the four wall distances with ``wall_view``."""
        return 4 if self.config.wall_view is None else 8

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

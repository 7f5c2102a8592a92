"""The entity observation layout shared by the environments and the policy.

Every agent's observation is a ``gymnasium.spaces.Dict`` with these keys:

``self``            ``(F_s,)``       the agent's own state; ``self[:2]`` is its position in the world
                                     frame (any fixed origin), ``self[2:4]`` its velocity.
``allies``          ``(N - 1, F_e)`` the teammates in agent-index order with the agent itself left out
                                     (agent ``i``'s row ``c`` is agent ``c + (c >= i)``), entity rows.
``allies_mask``     ``(N - 1,)``     1.0 for a present teammate, 0.0 for an absent (padded) one.
``opponents``       ``(M, F_e)``     the opponents in a fixed slot order (slot ``j`` is always opponent
                                     ``j``, so ``t`` and ``t + 1`` pair up), entity rows.
``opponents_mask``  ``(M,)``         1.0 for an alive opponent; dead ones are masked, their rows zero.
``team``            ``(2,)``         ``(episode key, step)``: identical for every member of one team at
                                     one step and (with overwhelming probability) different otherwise,
                                     so a policy can prove that a minibatch row group is one team.

Two optional keys say who each teammate and opponent row is; a space has both or neither (:func:`make_space` adds
them when given ``ally_rows`` and ``opponent_rows``). An environment that observes only each agent's nearest
entities sends them, so that its tables can be shorter than the team, in any row order (the environments of this
project send the nearest first) and hold different entities from step to step:

``allies_id``       ``(K_a,)``       the teammate's index in the team (``0 .. N - 1``) of each ``allies`` row, -1 for
                                     an absent row; the space's upper bound is ``N - 1``
``opponents_id``    ``(K_o,)``       the opponent's index (``0 .. M - 1``) of each ``opponents`` row, -1 for an absent
                                     row, the same opponent from ``t`` to ``t + 1`` whatever row it is in; the space's
                                     upper bound is ``M - 1``

Two optional keys hold the static entities of the world (obstacles, a base, ...), the landmarks; a space has
both or neither (:func:`make_space` adds them when ``n_landmarks > 0``):

``landmarks``       ``(L, F_e)``     landmark rows in a fixed slot order, entity rows (``VEL`` zero: they
                                     do not move; task extras zero), :func:`landmark_rows` builds them
``landmarks_mask``  ``(L,)``         1.0 for a present landmark, 0.0 for a padded one (row zero)

Without them (every task of this project) the policies have no landmark branch; a policy built on a space with
landmarks reads them (and takes an observation without them as one whose landmarks are all absent).

An entity row (teammate, opponent or landmark) has these columns, all in the agent's frame:

``[0:2]`` ``POS``        position relative to the agent (entity minus agent)
``[2:4]`` ``VEL``        velocity (world frame, not relative)
``[4]``   ``DIST``       distance to the agent, ``|POS|``
``[5:7]`` ``DIR``        unit direction from the agent, ``POS / DIST`` (zero at distance zero)
``[7:]``                 task extras, after :data:`ENTITY_DIM` columns; defender-attacker has one,
                         ``BASE_DIST``: the entity's distance to the base (the origin)

Rows of absent teammates and dead opponents are zero in every column. Distances and directions are
what a policy needs to find "the nearest one" without learning a square root; :func:`entity_rows` builds
them from the position and velocity columns, for the tasks of this project and for adapters alike.
Only the first four columns are required by the policies (``F_e >= 4``; any extra column is a feature).

The team size ``N`` is ``allies.shape[0] + 1`` and the number of opponents ``M`` is ``opponents.shape[0]``, unless the
space has the identity keys: then the tables hold ``K_a <= N - 1`` and ``K_o <= M`` rows (:func:`table_rows`) and
``N`` and ``M`` are the identities' upper bounds plus one (:func:`check_space`). The number of landmarks ``L`` is
``landmarks.shape[0]``; the weights of a policy never depend on any of them.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

SELF = "self"
ALLIES = "allies"
ALLIES_MASK = "allies_mask"
OPPONENTS = "opponents"
OPPONENTS_MASK = "opponents_mask"
TEAM = "team"
KEYS = (SELF, ALLIES, ALLIES_MASK, OPPONENTS, OPPONENTS_MASK, TEAM)
LANDMARKS = "landmarks"
LANDMARKS_MASK = "landmarks_mask"
LANDMARK_KEYS = (LANDMARKS, LANDMARKS_MASK)
"""The optional keys of the static entities."""
ALLIES_ID = "allies_id"
OPPONENTS_ID = "opponents_id"
ID_KEYS = (ALLIES_ID, OPPONENTS_ID)
"""The optional keys of the entities' identities (an observation of the nearest entities only)."""

POS = slice(0, 2)
VEL = slice(2, 4)
DIST = 4
DIR = slice(5, 7)
BASE_DIST = 7
ENTITY_DIM = 7
"""Columns of an entity row without task extras: position, velocity, distance, direction."""

# Episode keys are integers below 2**24 so that float32 stores them exactly.
TEAM_KEY_RANGE = 2**24


def make_space(
    n_agents: int, n_opponents: int, self_dim: int = 4, entity_dim: int = ENTITY_DIM, n_landmarks: int = 0,
    ally_rows: int | None = None, opponent_rows: int | None = None,
) -> spaces.Dict:
    """Build the observation space of one agent.

    :param n_agents: team size ``N`` (>= 1)
    :param n_opponents: number of opponents ``M`` (>= 1)
    :param self_dim: features of the agent's own state (>= 2, position first)
    :param entity_dim: features of a teammate, opponent or landmark row (>= 2, relative position first; the tasks
        of this project use :data:`ENTITY_DIM` plus their extras)
    :param n_landmarks: landmark slots ``L``; with 0 the space has no landmark keys
    :param ally_rows: rows ``K_a`` of the teammates table, with the identity keys (``None`` with ``opponent_rows``:
        every teammate has its row, no identity keys); at most ``N - 1``, at least 1 when ``N > 1``
    :param opponent_rows: rows ``K_o`` of the opponents table with the identity keys, ``1 .. M``
    """
    if n_landmarks < 0:
        raise ValueError(f"n_landmarks must be >= 0, got {n_landmarks}")
    if (ally_rows is None) != (opponent_rows is None):
        raise ValueError(f"give both ally_rows and opponent_rows or neither, got {ally_rows} and {opponent_rows}")
    identities = ally_rows is not None
    if identities and not (min(1, n_agents - 1) <= ally_rows <= n_agents - 1 and 1 <= opponent_rows <= n_opponents):
        raise ValueError(f"need 1 <= ally_rows <= N - 1 = {n_agents - 1} (0 for N = 1) and 1 <= opponent_rows <= M = "
                         f"{n_opponents}, got {ally_rows} and {opponent_rows}")
    k_a = ally_rows if identities else n_agents - 1
    k_o = opponent_rows if identities else n_opponents
    inf = np.float32(np.inf)
    tables = {
        SELF: spaces.Box(-inf, inf, (self_dim,), np.float32),
        ALLIES: spaces.Box(-inf, inf, (k_a, entity_dim), np.float32),
        ALLIES_MASK: spaces.Box(0.0, 1.0, (k_a,), np.float32),
        OPPONENTS: spaces.Box(-inf, inf, (k_o, entity_dim), np.float32),
        OPPONENTS_MASK: spaces.Box(0.0, 1.0, (k_o,), np.float32),
        TEAM: spaces.Box(0.0, inf, (2,), np.float32),
    }
    if identities:
        # The upper bound declares the team size (and the number of opponents), which the tables no longer show.
        tables[ALLIES_ID] = spaces.Box(-1.0, float(max(n_agents - 1, 0)), (k_a,), np.float32)
        tables[OPPONENTS_ID] = spaces.Box(-1.0, float(n_opponents - 1), (k_o,), np.float32)
    if n_landmarks > 0:
        tables[LANDMARKS] = spaces.Box(-inf, inf, (n_landmarks, entity_dim), np.float32)
        tables[LANDMARKS_MASK] = spaces.Box(0.0, 1.0, (n_landmarks,), np.float32)
    return spaces.Dict(tables)


def check_space(space: spaces.Space) -> tuple[int, int]:
    """Validate that ``space`` follows the layout; return ``(team size N, number of opponents M)``."""
    if not isinstance(space, spaces.Dict):
        raise ValueError(f"expected a Dict observation space with keys {KEYS}, got {space!r}")
    missing = [k for k in KEYS if k not in space.spaces]
    if missing:
        raise ValueError(f"observation space lacks the entity-layout keys {missing} (has {list(space.spaces)})")
    allies, opponents = space[ALLIES].shape, space[OPPONENTS].shape
    if len(allies) != 2 or len(opponents) != 2 or allies[1] != opponents[1]:
        raise ValueError(f"allies {allies} and opponents {opponents} must be (rows, F_e) tables with equal F_e")
    if space[SELF].shape[0] < 2 or opponents[1] < 4:
        raise ValueError("self rows need at least a 2-D position and entity rows a position and a velocity")
    present = [k for k in LANDMARK_KEYS if k in space.spaces]
    if present and len(present) != len(LANDMARK_KEYS):
        raise ValueError(f"a space with landmarks needs both of {LANDMARK_KEYS}, it has only {present}")
    if present:
        rows, mask = space[LANDMARKS].shape, space[LANDMARKS_MASK].shape
        if len(rows) != 2 or rows[1] != opponents[1] or mask != rows[:1]:
            raise ValueError(f"landmarks {rows} must be an (L, F_e) table with the opponents' F_e={opponents[1]} and "
                             f"landmarks_mask {mask} its (L,) mask")
    ids = [k for k in ID_KEYS if k in space.spaces]
    if ids and len(ids) != len(ID_KEYS):
        raise ValueError(f"a space with identities needs both of {ID_KEYS}, it has only {ids}")
    if not ids:
        return allies[0] + 1, opponents[0]
    sizes = []
    for key, table in ((ALLIES_ID, allies), (OPPONENTS_ID, opponents)):
        box = space[key]
        if box.shape != table[:1]:
            raise ValueError(f"{key} {box.shape} must hold one identity per row of its table {table}")
        sizes.append(int(box.high.max()) + 1 if box.shape[0] else 1)
    n_agents, n_opponents = sizes
    if allies[0] > n_agents - 1 or opponents[0] > n_opponents:
        raise ValueError(f"tables of {allies[0]} teammates and {opponents[0]} opponents are longer than the team "
                         f"(N={n_agents}) and the opponents (M={n_opponents}) their identities declare")
    return n_agents, n_opponents


def table_rows(space: spaces.Space) -> tuple[int, int]:
    """Rows of the teammates and opponents tables of a space of the layout: ``(N - 1, M)``, or ``(K_a, K_o)`` with
    the identity keys."""
    check_space(space)
    return space[ALLIES].shape[0], space[OPPONENTS].shape[0]


def has_identities(space: spaces.Space) -> bool:
    """Whether a space of the layout has the identity keys (its tables hold the nearest entities only)."""
    check_space(space)
    return ALLIES_ID in space.spaces


def landmark_count(space: spaces.Space) -> int:
    """Landmark slots ``L`` of a space of the layout, 0 when it has no landmark table."""
    check_space(space)
    return space[LANDMARKS].shape[0] if LANDMARKS in space.spaces else 0


def entity_rows(
    rel_pos: np.ndarray, vel: np.ndarray, mask: np.ndarray | None = None, extras: np.ndarray | None = None
) -> np.ndarray:
    """Entity rows with the layout's columns from relative positions and velocities.

    :param rel_pos: ``(..., K, 2)`` positions relative to the observing agent
    :param vel: ``(..., K, 2)`` velocities
    :param mask: ``(..., K)``, 0 for absent / dead entities, whose rows come out all zero (``None``: all present)
    :param extras: ``(..., K, X)`` task columns appended after :data:`ENTITY_DIM` (``None``: none)
    :return: ``(..., K, ENTITY_DIM + X)`` float32
    """
    rel_pos = np.asarray(rel_pos, dtype=np.float32)
    vel = np.asarray(vel, dtype=np.float32)
    extras = None if extras is None else np.asarray(extras, dtype=np.float32)
    n_extra = 0 if extras is None else extras.shape[-1]
    rows = np.empty((*np.broadcast_shapes(rel_pos.shape, vel.shape)[:-1], ENTITY_DIM + n_extra), np.float32)
    # Column by column: numpy copies along a long strided axis far faster than along a trailing axis of 2.
    for c in range(2):
        rows[..., POS.start + c] = rel_pos[..., c]
        rows[..., VEL.start + c] = vel[..., c]
    for c in range(n_extra):
        rows[..., ENTITY_DIM + c] = extras[..., c]
    fill_distances(rows)
    if mask is not None:
        rows *= np.asarray(mask, dtype=np.float32)[..., None]
    return rows


def landmark_rows(
    positions: np.ndarray, agent_pos: np.ndarray, mask: np.ndarray | None = None, entity_dim: int = ENTITY_DIM
) -> np.ndarray:
    """Landmark rows of the layout from world positions: :func:`entity_rows` of the positions relative to the agent,
    velocity zero (landmarks are static) and task extras zero.

    :param positions: ``(..., L, 2)`` landmark positions, world frame
    :param agent_pos: ``(..., 2)`` the observing agent's position, world frame
    :param mask: ``(..., L)``, 0 for absent landmarks, whose rows come out all zero (``None``: all present)
    :param entity_dim: width ``F_e`` of the rows (the space's, >= :data:`ENTITY_DIM`; the columns past it are zero)
    :return: ``(..., L, entity_dim)`` float32
    """
    if entity_dim < ENTITY_DIM:
        raise ValueError(f"landmark rows have at least the {ENTITY_DIM} columns of an entity row, got {entity_dim}")
    rel = np.asarray(positions, dtype=np.float32) - np.asarray(agent_pos, dtype=np.float32)[..., None, :]
    extras = np.zeros((*rel.shape[:-1], entity_dim - ENTITY_DIM), np.float32) if entity_dim > ENTITY_DIM else None
    return entity_rows(rel, np.zeros_like(rel), mask, extras)


def fill_distances(rows: np.ndarray) -> np.ndarray:
    """Write the ``DIST`` and ``DIR`` columns of float32 entity rows ``(..., F_e)`` from their ``POS`` columns.

    In place; returns ``rows``. This is the single definition of those columns, shared by :func:`entity_rows`
    and the batched environments, which gather the other columns into their output buffers themselves.
    """
    # Contiguous copies first: the arithmetic on them vectorises, on the strided columns it does not.
    x, y = rows[..., POS.start].copy(), rows[..., POS.start + 1].copy()
    dist = x * x
    dist += y * y
    np.sqrt(dist, out=dist)
    rows[..., DIST] = dist
    # 1 / d where d > 0 and exactly 0 at d == 0, without np.divide's slow where= path.
    inv = (dist > 0) / (dist + (dist == 0))
    x *= inv
    y *= inv
    rows[..., DIR.start] = x
    rows[..., DIR.start + 1] = y
    return rows


def team_size(space: spaces.Space) -> int:
    """Team size ``N`` declared by an observation space of the layout."""
    return check_space(space)[0]


def prediction_targets(obs: dict, next_obs: dict) -> tuple:
    """Targets of the opponent state prediction.

    The target of the opponent in row ``j`` for agent ``i`` is its position at ``t + 1`` expressed in agent ``i``'s
    frame at ``t``: ``next.opponents[k, :2] + next.self[:2] - self[:2]``, where row ``k`` at ``t + 1`` holds the same
    opponent (``k = j`` without identity keys; the row with the same ``opponents_id`` with them). It exists only
    when that opponent is observed at both ``t`` and ``t + 1``. Works on numpy arrays and torch tensors alike.

    :param obs: observations at ``t``, ``self`` of shape ``(B, F_s)``, ``opponents`` ``(B, K, F_e)``
    :param next_obs: observations at ``t + 1`` of the same rows (terminal observations where done)
    :return: ``(targets (B, K, 2), mask (B, K))``, in the rows of ``obs``
    """
    shift = next_obs[SELF][:, None, :2] - obs[SELF][:, None, :2]
    positions, seen = next_obs[OPPONENTS][..., :2], next_obs[OPPONENTS_MASK]
    if OPPONENTS_ID in obs:
        # same[b, j, k]: row k at t + 1 holds row j's opponent at t; each opponent has at most one row.
        same = (obs[OPPONENTS_ID][:, :, None] == next_obs[OPPONENTS_ID][:, None, :]) * seen[:, None, :]
        positions, seen = same @ positions, same.sum(-1)
    targets = positions + shift
    mask = obs[OPPONENTS_MASK] * seen
    return targets, mask


"""Task configurations: every option of both tasks, validated once.

Unknown options and invalid values raise ``ValueError`` naming the option; nothing is clipped.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

REWARD_MODES = ("team", "individual")
REFERENCE_ARENA = (2.0, 7, 50)
"""Predator-prey 5v2's arena half-size, entity count and episode limit: the density that ``density`` is relative to."""


def density_arena(n_agents: int, n_opponents: int, density: float, max_cycles: int = REFERENCE_ARENA[2]
                  ) -> tuple[float, int]:
    """The arena half-size and episode limit at ``density`` times 5v2's entities per unit of area.

    ``a = 2 sqrt((N + M) / (7 density))``; the limit grows with the arena's side, ``int(max_cycles * a / 2)``
    (``int(25 a)`` for the default 50), so that crossing the arena takes the same share of an episode.
    """
    if isinstance(density, bool) or not isinstance(density, (int, float)) or not math.isfinite(density) or density <= 0:
        raise ValueError(f"density must be a number > 0, got {density!r}")
    half, entities, limit = REFERENCE_ARENA
    a = half * math.sqrt((n_agents + n_opponents) / (entities * density))
    return a, max(1, int(max_cycles * a / half))


@dataclass(frozen=True)
class TaskConfig:
    """Options shared by both tasks (MPE defaults for the physics)."""

    n_agents: int
    """Size of the learning team (PettingZoo agents)."""
    n_opponents: int
    """Number of scripted opponents at the start of an episode."""
    max_cycles: int = 50
    """Episode limit in steps; reaching it is a truncation (the SB3 convention: a learner bootstraps through it)."""
    arena_half_size: float = 2.0
    """The arena is the walled box ``[-a, a]^2``."""
    dt: float = 0.1
    """Integration step of the second-order integrator."""
    damping: float = 0.25
    """Fraction of velocity lost every step."""
    agent_accel: float = 3.0
    """Acceleration of an agent's move action."""
    agent_max_speed: float = 1.0
    """Speed cap of the agents."""
    agent_size: float = 0.075
    """Radius of an agent."""
    opponent_accel: float = 4.0
    """Maximum acceleration of an opponent."""
    opponent_max_speed: float = 1.3
    """Speed cap of the opponents."""
    opponent_size: float = 0.05
    """Radius of an opponent."""
    success_reward: float = 10.0
    """Team reward when every opponent has been removed."""
    capture_reward: float = 1.0
    """Team reward per opponent removed in a step."""
    reward: str = "team"
    """``"team"``: every agent gets the team reward (captures, success, failure, minus ``distance_coef`` times the
    mean over alive opponents of the distance to the nearest agent). ``"individual"``: per-agent credit, each
    agent's own potential-based shaping ``gamma * phi(s') - phi(s)`` with ``phi = -potential_coef`` times its
    distance to its nearest alive opponent (0 once none is alive or the task ended in success or failure),
    ``capture_reward`` to the agent that removed an opponent (split between several
    touching it in the same step), and the team's ``success_reward`` / ``-failure_penalty`` to every agent."""
    distance_coef: float = 0.1
    """Team shaping: minus this times the mean, over alive opponents, of the distance to the nearest agent."""
    potential_coef: float = 10.0
    """Individual shaping: scale of the potential ``phi`` (per unit of distance)."""
    shaping_gamma: float = 0.99
    """Individual shaping: the discount in ``gamma * phi(s') - phi(s)``; set it to the learner's gamma."""
    sensing_range: float | None = None
    """Entities farther than this from an observer are out of its observation (mask 0, row zero), as beyond a
    robot's sensors; a teammate out of range is also out of its communication (``None``: every entity is seen)."""
    wall_view: float | None = None
    """The self row gains four columns: the distances to the west, east, south and north walls, each clipped at
    this, so that a policy can know where the walls are without reading its position in the world (``None``: the
    self row is position and velocity)."""
    observed_allies: int | None = None
    """The teammates table holds only each agent's nearest this many teammates (within the sensing range), nearest
    first, and the observation gains the identity keys of :mod:`sb3_rgr.layout` (``None``: every teammate, in
    index order; with ``observed_opponents`` set, every teammate nearest first with identities)."""
    observed_opponents: int | None = None
    """The opponents table holds only each agent's nearest this many alive opponents (within the sensing range),
    nearest first, with their identities (``None``: every opponent in its fixed row; with ``observed_allies`` set,
    every opponent nearest first with identities)."""

    def __post_init__(self) -> None:
        if self.reward not in REWARD_MODES:
            raise ValueError(f"reward must be one of {REWARD_MODES}, got {self.reward!r}")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value is None and f.type.endswith("| None"):
                continue
            if f.type == "str":
                continue
            if f.type == "bool":
                if not isinstance(value, bool):
                    raise ValueError(f"{f.name} must be True or False, got {value!r}")
                continue
            if f.type.startswith("int"):
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ValueError(f"{f.name} must be an integer, got {value!r}")
            elif isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{f.name} must be a number, got {value!r}")
            elif not math.isfinite(value):
                raise ValueError(f"{f.name} must be finite, got {value!r}")
        for name in ("n_agents", "n_opponents", "max_cycles"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        for name in self._positive():
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in self._non_negative():
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 <= self.shaping_gamma <= 1:
            raise ValueError(f"shaping_gamma must be in [0, 1], got {self.shaping_gamma!r}")
        if not 0 <= self.damping < 1:
            raise ValueError(f"damping must be in [0, 1), got {self.damping!r}")
        for name in ("sensing_range", "wall_view", "observed_allies", "observed_opponents"):
            if getattr(self, name) is not None and getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0 or None, got {getattr(self, name)!r}")
        if max(self.agent_size, self.opponent_size) >= self.arena_half_size:
            raise ValueError("entity sizes must be smaller than arena_half_size")

    @property
    def identities(self) -> bool:
        """Whether the observation holds the nearest entities with their identities (``observed_*`` set)."""
        return self.observed_allies is not None or self.observed_opponents is not None

    def observed_rows(self) -> tuple[int, int]:
        """Rows of the teammates and opponents tables: ``(N - 1, M)`` capped at ``observed_allies`` and
        ``observed_opponents``."""
        allies, opponents = self.n_agents - 1, self.n_opponents
        return (allies if self.observed_allies is None else min(allies, self.observed_allies),
                opponents if self.observed_opponents is None else min(opponents, self.observed_opponents))

    def table_rows(self) -> dict[str, int]:
        """``sb3_rgr.layout.make_space``'s ``ally_rows`` and ``opponent_rows`` of the team's observation, empty without
        identities."""
        return dict(zip(("ally_rows", "opponent_rows"), self.observed_rows())) if self.identities else {}

    def _positive(self) -> tuple[str, ...]:
        return (
            "arena_half_size", "dt", "agent_accel", "agent_max_speed", "agent_size",
            "opponent_accel", "opponent_max_speed", "opponent_size",
        )

    def _non_negative(self) -> tuple[str, ...]:
        return ("success_reward", "capture_reward", "distance_coef", "potential_coef")

    @classmethod
    def from_options(cls, **options) -> TaskConfig:
        """Build a config, turning unknown option names into a ``ValueError``."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ValueError(f"unknown option(s) {unknown} for {cls.__name__}; known: {sorted(known)}")
        return cls(**options)


@dataclass(frozen=True)
class PredatorPreyConfig(TaskConfig):
    """Predator-prey: predators (agents) eat repulsion-driven prey (opponents)."""

    n_agents: int = 5
    n_opponents: int = 2
    repulsion_range: float = 1.0
    """A prey feels a predator closer than this (force falls linearly from 1 at contact to 0 here)."""
    repulsion_gain: float = 1.0
    """Weight of the predators' repulsion in the prey's steering force."""
    wall_range: float = 0.4
    """A prey feels a wall closer than this (force falls linearly to 0 here)."""
    wall_gain: float = 1.5
    """Weight of the walls' repulsion in the prey's steering force."""
    spawn_clearance: float = 0.4
    """Prey spawn at least this far from every predator."""

    def _positive(self) -> tuple[str, ...]:
        return super()._positive() + ("repulsion_range", "wall_range")

    def _non_negative(self) -> tuple[str, ...]:
        return super()._non_negative() + ("repulsion_gain", "wall_gain", "spawn_clearance")


@dataclass(frozen=True)
class DefenderAttackerConfig(TaskConfig):
    """Defender-attacker: defenders (agents) intercept Velocity-Obstacle attackers (opponents) heading to the base."""

    n_agents: int = 2
    n_opponents: int = 3
    opponent_accel: float = 2.0
    opponent_max_speed: float = 0.5
    base_radius: float = 0.25
    """Radius of the base at the centre; an attacker touching it ends the episode in failure."""
    failure_penalty: float = 10.0
    """Team reward is minus this when an attacker reaches the base."""
    attacker_spawn_min: float = 1.5
    """Attackers spawn at a distance from the base in ``[attacker_spawn_min, attacker_spawn_max]``."""
    attacker_spawn_max: float = 2.0
    defender_spawn_radius: float = 0.5
    """Defenders spawn within this distance of the base."""
    vo_horizon: float = 1.0
    """Time horizon of the velocity obstacles: collisions later than this are ignored."""
    vo_margin: float = 0.1
    """Safety margin added to the attacker + defender radii in the velocity obstacles."""
    vo_headings: int = 16
    """Candidate headings, evenly spaced around the direction to the base."""
    vo_speeds: int = 2
    """Candidate speed levels per heading (max speed times k / vo_speeds); the zero velocity is always a candidate."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.attacker_spawn_min > self.attacker_spawn_max:
            raise ValueError(
                f"attacker_spawn_min ({self.attacker_spawn_min}) must be <= "
                f"attacker_spawn_max ({self.attacker_spawn_max})"
            )

    def _positive(self) -> tuple[str, ...]:
        return super()._positive() + (
            "base_radius", "attacker_spawn_min", "attacker_spawn_max", "vo_horizon", "vo_headings", "vo_speeds",
        )

    def _non_negative(self) -> tuple[str, ...]:
        return super()._non_negative() + ("failure_penalty", "defender_spawn_radius", "vo_margin")

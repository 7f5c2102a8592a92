"""Registry of the tasks: name -> (config class, batched task class, agent names, the names of the two sides)."""

from __future__ import annotations

from dataclasses import dataclass

from .config import DefenderAttackerConfig, PredatorPreyConfig, TaskConfig, density_arena
from .core import BatchedTask
from .defender_attacker import DefenderAttackerTask
from .predator_prey import PredatorPreyTask


@dataclass(frozen=True)
class TaskSpec:
    """A task: its name, versioned env name, config and batched task classes, the agent name prefixes of the team
    and of its opponents, and the names of the two sides (``sides[0]`` the team, ``sides[1]`` the opponents)."""

    name: str
    env_name: str
    config_cls: type[TaskConfig]
    task_cls: type[BatchedTask]
    agent_prefix: str
    opponent_prefix: str
    sides: tuple[str, str]

    def side_env_name(self, side: str) -> str:
        """The versioned name of the SB3 env whose rows are ``side``: the task's own for the team
        (``predator_prey_v0``), ``{side}_vs_{team}_v0`` for the opponents (``prey_vs_predators_v0``)."""
        if side not in self.sides:
            raise ValueError(f"{self.name} has no side {side!r}; its sides are {list(self.sides)}")
        if side == self.sides[0]:
            return self.env_name
        return f"{side}_vs_{self.sides[0]}_v{self.env_name.rsplit('_v', 1)[1]}"


TASKS = {
    "predator-prey": TaskSpec("predator-prey", "predator_prey_v0", PredatorPreyConfig, PredatorPreyTask, "predator",
                              "prey", ("predators", "prey")),
    "defender-attacker": TaskSpec("defender-attacker", "defender_attacker_v0", DefenderAttackerConfig,
                                  DefenderAttackerTask, "defender", "attacker", ("defenders", "attackers")),
}


def side_of_env_name(env_name: str | None) -> tuple[str, str] | None:
    """The task and side whose SB3 env is named ``env_name`` (``"prey_vs_predators_v0"`` -> ``("predator-prey",
    "prey")``), else ``None``."""
    return next(((spec.name, side) for spec in TASKS.values() for side in spec.sides
                 if spec.side_env_name(side) == env_name), None)


def task_of_env_name(env_name: str | None) -> str | None:
    """The task whose versioned env name is ``env_name`` (``"predator_prey_v0"`` -> ``"predator-prey"``; either
    side's name), else ``None``."""
    found = side_of_env_name(env_name)
    return None if found is None else found[0]


def get_task(name: str) -> TaskSpec:
    """Look a task up by name (``predator-prey`` / ``defender-attacker``; ``_`` accepted for ``-``)."""
    key = str(name).replace("_", "-")
    if key not in TASKS:
        raise ValueError(f"unknown task {name!r}; choose one of {sorted(TASKS)}")
    return TASKS[key]


def make_config(task: str, n_agents: int | None = None, n_opponents: int | None = None,
                density: float | None = None, **options) -> TaskConfig:
    """Validated config of ``task``; ``None`` sizes take the task's defaults.

    :param density: predator-prey only: entities per unit of area relative to 5v2's; the arena grows with the teams
        and the episode limit with its side (:func:`~envs.config.density_arena`, ``max_cycles`` the limit at 5v2's
        arena), so ``arena_half_size`` is not given with it (``None``: the options' arena)
    """
    spec = get_task(task)
    if n_agents is not None:
        options["n_agents"] = n_agents
    if n_opponents is not None:
        options["n_opponents"] = n_opponents
    if density is not None:
        if spec.config_cls is not PredatorPreyConfig:
            raise ValueError(f"density is a predator-prey option: {spec.name}'s base and spawn ring do not scale")
        if "arena_half_size" in options:
            raise ValueError("give density or arena_half_size, not both: density sets the arena")
        cls = spec.config_cls
        n, m = options.get("n_agents", cls.n_agents), options.get("n_opponents", cls.n_opponents)
        options["arena_half_size"], options["max_cycles"] = density_arena(
            n, m, density, options.get("max_cycles", cls.max_cycles))
    return spec.config_cls.from_options(**options)

"""Registry of the tasks: name -> (config class, batched task class, agent name prefix)."""

from __future__ import annotations

from dataclasses import dataclass

from .config import DefenderAttackerConfig, PredatorPreyConfig, TaskConfig
from .core import BatchedTask
from .defender_attacker import DefenderAttackerTask
from .predator_prey import PredatorPreyTask


@dataclass(frozen=True)
class TaskSpec:
    name: str
    env_name: str
    config_cls: type[TaskConfig]
    task_cls: type[BatchedTask]
    agent_prefix: str


TASKS = {
    "predator-prey": TaskSpec("predator-prey", "predator_prey_v0", PredatorPreyConfig, PredatorPreyTask, "predator"),
    "defender-attacker": TaskSpec(
        "defender-attacker", "defender_attacker_v0", DefenderAttackerConfig, DefenderAttackerTask, "defender"
    ),
}


def task_of_env_name(env_name: str | None) -> str | None:
    """The task whose versioned env name is ``env_name`` (``"predator_prey_v0"`` -> ``"predator-prey"``), else
    ``None``."""
    return next((spec.name for spec in TASKS.values() if spec.env_name == env_name), None)


def get_task(name: str) -> TaskSpec:
    """Look a task up by name (``predator-prey`` / ``defender-attacker``; ``_`` accepted for ``-``)."""
    key = str(name).replace("_", "-")
    if key not in TASKS:
        raise ValueError(f"unknown task {name!r}; choose one of {sorted(TASKS)}")
    return TASKS[key]


def make_config(task: str, n_agents: int | None = None, n_opponents: int | None = None, **options) -> TaskConfig:
    """Validated config of ``task``; ``None`` sizes take the task's defaults."""
    spec = get_task(task)
    if n_agents is not None:
        options["n_agents"] = n_agents
    if n_opponents is not None:
        options["n_opponents"] = n_opponents
    return spec.config_cls.from_options(**options)

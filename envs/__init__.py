"""The two adversarial particle-world tasks of CPF-RGR as PettingZoo environments and SB3 VecEnvs.

The SB3 VecEnvs load on first use (``envs.make_vec_env`` imports SB3 and torch then), so that the tasks, their
PettingZoo envs and a policy player that runs without torch (:mod:`sb3_rgr.onnx`) import neither.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from .actions import SCRIPTED
from .pool import OpponentPool
from .tasks import TASKS, get_task, make_config
from .two_teams import TwoTeamsParallelEnv, two_teams_env

if TYPE_CHECKING:
    from .vec_env import BACKENDS, NativeVecEnv, make_vec_env

_LAZY = ("BACKENDS", "NativeVecEnv", "make_vec_env")

__all__ = ["BACKENDS", "SCRIPTED", "TASKS", "NativeVecEnv", "OpponentPool", "TwoTeamsParallelEnv", "get_task",
           "make_config", "make_vec_env", "two_teams_env"]


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'envs' has no attribute {name!r}")
    value = getattr(importlib.import_module("envs.vec_env"), name)
    globals()[name] = value
    return value

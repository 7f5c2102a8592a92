"""The two adversarial particle-world tasks of CPF-RGR as PettingZoo environments and SB3 VecEnvs."""

from .actions import SCRIPTED
from .pool import OpponentPool
from .tasks import TASKS, get_task, make_config
from .two_teams import TwoTeamsParallelEnv, two_teams_env
from .vec_env import BACKENDS, NativeVecEnv, make_vec_env

__all__ = ["BACKENDS", "SCRIPTED", "TASKS", "NativeVecEnv", "OpponentPool", "TwoTeamsParallelEnv", "get_task",
           "make_config", "make_vec_env", "two_teams_env"]

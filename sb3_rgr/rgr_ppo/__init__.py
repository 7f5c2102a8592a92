from sb3_rgr.rgr_ppo.buffers import TeamDictRolloutBuffer, TeamDictRolloutBufferSamples
from sb3_rgr.rgr_ppo.policies import EntityMLPPolicy, MultiInputPolicy, RGRPolicy
from sb3_rgr.rgr_ppo.rgr_ppo import RGRPPO, seed_vec_env

__all__ = [
    "RGRPPO",
    "EntityMLPPolicy",
    "MultiInputPolicy",
    "RGRPolicy",
    "TeamDictRolloutBuffer",
    "TeamDictRolloutBufferSamples",
    "seed_vec_env",
]

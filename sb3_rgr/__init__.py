"""sb3-rgr: relational graph reasoning (CPF-RGR) and TRANSFER for Stable-Baselines3."""

__version__ = "0.1.0"

from sb3_rgr.extractor import RGRExtractor  # noqa: E402
from sb3_rgr.policies import EntityMLPPolicy, RGRPolicy, TeamPolicy  # noqa: E402
from sb3_rgr.rgr_ppo import RGRPPO, TeamDictRolloutBuffer  # noqa: E402
from sb3_rgr.transfer import load_into  # noqa: E402

__all__ = [
    "RGRPPO", "EntityMLPPolicy", "RGRExtractor", "RGRPolicy", "TeamDictRolloutBuffer", "TeamPolicy", "__version__",
    "load_into",
]

"""sb3-rgr: relational graph reasoning (CPF-RGR) and TRANSFER for Stable-Baselines3.

The classes load on first use (``from sb3_rgr import RGRPPO`` imports torch and SB3 then); ``sb3_rgr.recipes``
needs neither, so a command line can read the tuned defaults before it imports them.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from sb3_rgr import recipes

__version__ = "0.1.0"

_EXPORTS = {
    "RGRExtractor": "sb3_rgr.extractor",
    "EntityMLPPolicy": "sb3_rgr.policies",
    "FrozenPolicy": "sb3_rgr.frozen",
    "RGRPolicy": "sb3_rgr.policies",
    "TeamPolicy": "sb3_rgr.policies",
    "RGRPPO": "sb3_rgr.rgr_ppo",
    "TeamDictRolloutBuffer": "sb3_rgr.rgr_ppo",
    "load_into": "sb3_rgr.transfer",
}
_SUBMODULES = ("adapters", "distributions", "extractor", "flat", "frozen", "intrinsic", "kernels", "layout",
               "modules", "policies", "rgr_ppo", "transfer")

if TYPE_CHECKING:
    from sb3_rgr.extractor import RGRExtractor
    from sb3_rgr.frozen import FrozenPolicy
    from sb3_rgr.policies import EntityMLPPolicy, RGRPolicy, TeamPolicy
    from sb3_rgr.rgr_ppo import RGRPPO, TeamDictRolloutBuffer
    from sb3_rgr.transfer import load_into

__all__ = [
    "RGRPPO", "EntityMLPPolicy", "FrozenPolicy", "RGRExtractor", "RGRPolicy", "TeamDictRolloutBuffer", "TeamPolicy",
    "__version__", "load_into", "recipes",
]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f"sb3_rgr.{name}")
    else:
        raise AttributeError(f"module 'sb3_rgr' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS, *_SUBMODULES})

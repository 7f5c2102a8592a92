"""Policy aliases of RGRPPO (sb3-contrib style)."""

from sb3_rgr.policies import EntityMLPPolicy, MultiInputRGRPolicy, RGRPolicy

MultiInputPolicy = MultiInputRGRPolicy

__all__ = ["EntityMLPPolicy", "MultiInputPolicy", "RGRPolicy"]

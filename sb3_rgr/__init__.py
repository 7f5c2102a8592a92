"""sb3-rgr: relational graph reasoning (CPF-RGR) and TRANSFER for Stable-Baselines3."""

__version__ = "0.1.0"

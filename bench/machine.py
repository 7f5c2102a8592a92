"""A one-line description of the machine a benchmark ran on (kept in ``rgr_cli.machine``, which sweeps use too)."""

from rgr_cli.machine import describe

__all__ = ["describe"]

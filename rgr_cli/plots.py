"""Figures: training curves of several runs on one figure (the paper's Fig. 3), and success rate against the
number of opponents for the generalisation sweep (Fig. 4)."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from . import runs
from .runlog import read_progress_csv
from .stats import Summary

CURVES = (("rollout/success_rate", "success rate (last 100 episodes)"), ("rollout/ep_rew_mean", "episode return"))


def _tensorboard_curves(folder: Path) -> dict[str, list[float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    accumulator = EventAccumulator(str(folder), size_guidance={"scalars": 0})
    accumulator.Reload()
    tags = set(accumulator.Tags().get("scalars", []))
    columns: dict[str, list[float]] = {}
    for key, _ in CURVES:
        if key in tags:
            events = accumulator.Scalars(key)
            columns[f"{key}@steps"] = [float(e.step) for e in events]
            columns[key] = [float(e.value) for e in events]
    return columns


def run_curves(run_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{metric: (env steps, values)}`` of a run, from ``progress.csv`` or else its TensorBoard events."""
    curves = {}
    csv_path = run_dir / runs.PROGRESS
    if csv_path.is_file():
        columns = read_progress_csv(csv_path)
        steps = np.asarray(columns.get("env_steps", []))
        for key, _ in CURVES:
            values = np.asarray(columns.get(key, [math.nan] * len(steps)))
            keep = np.isfinite(values)
            if keep.any():
                curves[key] = (steps[keep], values[keep])
        return curves
    tb = run_dir / runs.TENSORBOARD
    if tb.is_dir():
        columns = _tensorboard_curves(tb)
        for key, _ in CURVES:
            if key in columns:
                curves[key] = (np.asarray(columns[f"{key}@steps"]), np.asarray(columns[key]))
    return curves


def plot_training_curves(run_dirs: Sequence[Path], labels: Sequence[str], path: str | os.PathLike) -> Path:
    """Success rate and return against environment steps, one line per run, to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(CURVES), figsize=(6 * len(CURVES), 4), squeeze=False)
    drawn = 0
    for run_dir, label in zip(run_dirs, labels, strict=True):
        curves = run_curves(Path(run_dir))
        for ax, (key, _) in zip(axes[0], CURVES, strict=True):
            if key in curves:
                steps, values = curves[key]
                ax.plot(steps, values, label=label, marker="." if len(steps) < 30 else None)
                drawn += 1
    if not drawn:
        plt.close(fig)
        raise ValueError(f"no training curves found in {', '.join(map(str, run_dirs))}")
    for ax, (_, title) in zip(axes[0], CURVES, strict=True):
        ax.set_xlabel("environment steps")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend()
    return _save(fig, path)


def plot_generalization(summaries: Sequence[Summary], path: str | os.PathLike) -> Path:
    """Success rate with its 95% interval against the number of opponents, one line per policy and team
    size, to a PNG. Only ``policy``, ``scenario``, ``sr``, ``sr_low`` and ``sr_high`` are read, so the study's
    means over seeds can be drawn the same way."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=(6, 4))
    groups: dict[tuple[str, int], list[Summary]] = {}
    for s in summaries:
        groups.setdefault((s.policy, int(s.scenario.split("v")[0])), []).append(s)
    for (policy, n_agents), items in groups.items():
        if len(items) < 2:
            continue
        items.sort(key=lambda s: int(s.scenario.split("v")[1]))
        x = [int(s.scenario.split("v")[1]) for s in items]
        y = np.array([s.sr for s in items])
        err = np.array([[s.sr - s.sr_low for s in items], [s.sr_high - s.sr for s in items]])
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=f"{policy}, {n_agents} agents")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("number of opponents")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)


def plot_capture_curves(summaries: Sequence[Summary], path: str | os.PathLike) -> Path:
    """The time-to-capture curves (:attr:`~rgr_cli.stats.Summary.capture_curve`): the percentage of the opponents
    removed by each step, one panel per scenario, one line per policy, to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = list(dict.fromkeys(s.scenario for s in summaries if s.capture_curve))
    fig, axes = plt.subplots(1, len(scenarios), figsize=(4.5 * len(scenarios), 3.6), squeeze=False)
    for ax, scenario in zip(axes[0], scenarios):
        for s in (s for s in summaries if s.scenario == scenario and s.capture_curve):
            ax.plot(np.arange(1, len(s.capture_curve) + 1), s.capture_curve, label=s.policy)
        ax.set_title(scenario)
        ax.set_xlabel("step")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("opponents removed by then (%)")
    axes[0][-1].legend(fontsize=8)
    return _save(fig, path)


def mean_band(curves: Sequence[tuple[np.ndarray, np.ndarray]], n_grid: int = 100):
    """``(steps, mean, low, high)`` of several seeds' curves on a common grid, where every seed has data; the band
    is the range over the seeds."""
    start = max(float(steps[0]) for steps, _ in curves)
    stop = min(float(steps[-1]) for steps, _ in curves)
    grid = np.linspace(start, stop, n_grid) if stop > start else np.array([stop])
    values = np.stack([np.interp(grid, steps, vals) for steps, vals in curves])
    return grid, values.mean(axis=0), values.min(axis=0), values.max(axis=0)


def plot_seed_bands(groups: dict[str, dict[str, Sequence[Path]]], path: str | os.PathLike,
                    key: str = "rollout/success_rate") -> Path:
    """Training success rate against env steps: one panel per ``groups`` key, one line per method (the mean over
    its seeds' run folders) with the range over seeds as a band, to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(groups), figsize=(5.5 * len(groups), 4), squeeze=False)
    drawn = 0
    for ax, (title, methods) in zip(axes[0], groups.items(), strict=True):
        for label, run_dirs in methods.items():
            curves = [c[key] for c in (run_curves(Path(d)) for d in run_dirs) if key in c and len(c[key][0])]
            if not curves:
                continue
            steps, mean, low, high = mean_band(curves)
            line, = ax.plot(steps / 1e6, 100 * mean, label=f"{label} ({len(curves)} seed{'s' * (len(curves) > 1)})")
            ax.fill_between(steps / 1e6, 100 * low, 100 * high, color=line.get_color(), alpha=0.2, lw=0)
            drawn += 1
        ax.set_title(title)
        ax.set_xlabel("environment steps (M)")
        ax.set_ylabel("training SR % (last 100 episodes)")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if not drawn:
        plt.close(fig)
        raise ValueError("no training curves in the run folders")
    return _save(fig, path)


def _save(fig, path: str | os.PathLike) -> Path:
    """Write ``fig`` to a PNG at ``path`` (parents created) and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path

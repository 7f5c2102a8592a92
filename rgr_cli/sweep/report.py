"""The aggregate of a sweep, read from its trials' run folders: per-seed rows and the mean over seeds of every
method and scenario, beside the reference teams, as ``results.{md,csv,json}``, and ``sr_curves.png``.

Every trial's row is train.py's own evaluation (``RUN/eval/results.json``: the same seeded test episodes for every
method of a scenario), so the table needs no Ray and can be rebuilt from the folders at any time.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..stats import mean_ci
from ..tables import _atomic_write, _markdown
from .config import Point
from .folders import finished_results

FIELDS = ("task", "scenario", "method", "label", "seed", "n_seeds", "episodes", "mr", "mr_ci", "sr", "sr_low",
          "sr_high", "el", "el_ci", "run_dir")
REFERENCE_METHODS = ("greedy", "scripted", "random")
"""The reference rows a trial's results carry: the team's greedy and random teams, or, for a trial of the opponents'
side (``--learn prey``), that side's scripted rule and random moves."""


def seed_row(point: Point, row: dict[str, Any]) -> dict[str, Any]:
    """A trial's evaluation row (one scenario) in the aggregate's columns."""
    return {"task": row["task"], "scenario": row["scenario"], "method": point.method,
            "label": point.label, "seed": point.seed, "n_seeds": 1, "episodes": row["episodes"],
            **{k: row[k] for k in ("mr", "mr_ci", "sr", "sr_low", "sr_high", "el", "el_ci")},
            "run_dir": point.run_dir}


def mean_row(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Mean over seeds with a 95 % t interval across the seeds (the spread of the method, not of one test set)."""
    sr, sr_half = mean_ci([r["sr"] for r in rows])
    mr, mr_half = mean_ci([r["mr"] for r in rows])
    el, el_half = mean_ci([r["el"] for r in rows])
    low = math.nan if math.isnan(sr_half) else max(0.0, sr - sr_half)
    high = math.nan if math.isnan(sr_half) else min(100.0, sr + sr_half)
    first = rows[0]
    return {**{k: first[k] for k in ("task", "scenario", "method", "label")}, "seed": "mean", "n_seeds": len(rows),
            "episodes": sum(r["episodes"] for r in rows), "mr": mr, "mr_ci": mr_half, "sr": sr, "sr_low": low,
            "sr_high": high, "el": el, "el_ci": el_half, "run_dir": ""}


def reference_row(row: dict[str, Any]) -> dict[str, Any]:
    """A reference team's evaluation row in the aggregate's columns."""
    return {"task": row["task"], "scenario": row["scenario"], "method": row["method"], "label": row["policy"],
            "seed": "-", "n_seeds": 0, "episodes": row["episodes"],
            **{k: row[k] for k in ("mr", "mr_ci", "sr", "sr_low", "sr_high", "el", "el_ci")}, "run_dir": ""}


def collect(points: Sequence[Point]) -> tuple[list[dict[str, Any]], list[str]]:
    """``(rows, missing)``: per-seed rows, then per method (and variant) the mean over its seeds, then the reference
    teams, per scenario in grid order; ``missing`` names the trials without a finished evaluation."""
    rows: list[dict[str, Any]] = []
    missing = []
    for scenario in dict.fromkeys(p.scenario for p in points):
        references: dict[str, dict[str, Any]] = {}
        for label in dict.fromkeys(p.label for p in points if p.scenario == scenario):
            seeds = []
            for point in (p for p in points if p.scenario == scenario and p.label == label):
                results = finished_results(Path(point.run_dir))
                if not results:
                    missing.append(point.key)
                    continue
                seeds.append(seed_row(point, results[0]))
                for r in results[1:]:
                    if r["method"] in REFERENCE_METHODS:
                        references.setdefault(r["method"], reference_row(r))
            rows += seeds
            if seeds:
                rows.append(mean_row(seeds))
        rows += [references[m] for m in REFERENCE_METHODS if m in references]
    return rows, missing


def fmt_pm(value: float, half: float, digits: int) -> str:
    if value is None or math.isnan(value):
        return "n/a"
    return f"{value:.{digits}f}" if math.isnan(half) else f"{value:.{digits}f} ± {half:.{digits}f}"


def fmt_sr(row: dict[str, Any]) -> str:
    if math.isnan(row["sr_low"]):
        return f"{row['sr']:.1f} (1 seed)" if row["seed"] == "mean" else f"{row['sr']:.1f}"
    return f"{row['sr']:.1f} [{row['sr_low']:.1f}, {row['sr_high']:.1f}]"


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """One block per scenario: per-seed rows (Wilson interval of the test episodes), the mean over seeds (t interval
    across seeds) in bold, the reference teams."""
    header = ["Scenario", "Method", "Seed", "Mean Reward (MR)", "Success Rate % (SR) [95% CI]", "Episode Length (EL)",
              "Episodes"]
    body = []
    last = None
    for r in rows:
        seed = f"**mean of {r['n_seeds']}**" if r["seed"] == "mean" else str(r["seed"])
        body.append([r["scenario"] if r["scenario"] != last else "", r["label"], seed, fmt_pm(r["mr"], r["mr_ci"], 2),
                     fmt_sr(r), fmt_pm(r["el"], r["el_ci"], 1), str(r["episodes"])])
        last = r["scenario"]
    return _markdown(header, body)


def write_tables(rows: Sequence[dict[str, Any]], out_dir: Path, title: str, notes: Sequence[str] = ()) -> dict:
    """``results.md`` (title, notes, table), ``results.csv`` and ``results.json`` in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"markdown": out_dir / "results.md", "csv": out_dir / "results.csv", "json": out_dir / "results.json"}
    text = "\n\n".join([f"# {title}", *notes, markdown_table(rows)]) + "\n"
    _atomic_write(paths["markdown"], text)
    tmp = paths["csv"].with_name(f".results.csv.tmp-{os.getpid()}")
    with open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, paths["csv"])
    clean = [{k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()} for r in rows]
    _atomic_write(paths["json"], json.dumps(clean, indent=2))
    return paths


def curve_groups(points: Sequence[Point]) -> dict[str, dict[str, list[Path]]]:
    """``{panel title: {method label: run folders of its seeds}}`` for :func:`rgr_cli.plots.plot_seed_bands`."""
    groups: dict[str, dict[str, list[Path]]] = {}
    for p in points:
        title = f"{p.key.split('__')[0]} {p.scenario}"
        groups.setdefault(title, {}).setdefault(p.label, []).append(Path(p.run_dir))
    return groups


def write_aggregate(args, train_argv: Sequence[str], points: Sequence[Point], root: Path, wall_s: float) -> None:
    """``results.{md,csv,json}`` and ``sr_curves.png`` of a finished (or partly finished) sweep, printed too.

    :param args: the sweep's ``SweepArgs``
    :param train_argv: the train.py options given to every trial
    :param wall_s: wall time of the sweep, every process that ran it added up (``wall_s.txt``)
    """
    from ..machine import describe
    from ..plots import plot_seed_bands

    rows, missing = collect(points)
    notes = [
        f"{len(points)} trials: methods {', '.join(args.methods)} x seeds {', '.join(map(str, args.seeds))} x "
        f"scenarios {', '.join(dict.fromkeys(p.scenario for p in points))}; train.py options: "
        f"`{' '.join(train_argv) or '(defaults)'}`.",
        f"Wall time of the sweep: {wall_s / 60:.1f} min on {describe()}.",
        "Per-seed SR intervals are Wilson intervals over the test episodes; the mean-over-seeds row gives a 95 % t "
        "interval across seeds, MR and EL give mean ± 95 % t half-width.",
    ]
    if missing:
        notes.append(f"Not finished (no evaluation): {', '.join(missing)}.")
    paths = write_tables(rows, root, f"Sweep {root.name}", notes)
    print(markdown_table(rows))
    figure = ""
    try:
        figure = str(plot_seed_bands(curve_groups(points), root / "sr_curves.png"))
    except ValueError as exc:
        print(f"no curves: {exc}")
    print(f"written: {paths['markdown']}, {paths['csv']}, {paths['json']} {figure}", flush=True)

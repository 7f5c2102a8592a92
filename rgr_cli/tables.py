"""Result tables in the layout of the paper: Table I / II (one block per scenario, one row per method, MR / SR /
EL) and Table III (generalisation: one row per test scenario, the methods side by side), as Markdown, CSV and
JSON."""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path

from .stats import Summary


def _pm(value: float, half: float, digits: int) -> str:
    if math.isnan(value):
        return "n/a"
    if math.isnan(half):
        return f"{value:.{digits}f}"
    return f"{value:.{digits}f} ± {half:.{digits}f}"


def fmt_mr(s: Summary) -> str:
    return _pm(s.mr, s.mr_ci, 2)


def fmt_el(s: Summary) -> str:
    return _pm(s.el, s.el_ci, 1)


def fmt_caught(s: Summary) -> str:
    """The catch rate (opponents removed per opponent) with its 95% bootstrap interval, ``n/a`` where it was not
    counted."""
    if math.isnan(s.catch_rate):
        return "n/a"
    if math.isnan(s.catch_low):
        return f"{s.catch_rate:.1f}"
    return f"{s.catch_rate:.1f} [{s.catch_low:.1f}, {s.catch_high:.1f}]"


def fmt_sr(s: Summary) -> str:
    if math.isnan(s.sr):
        return "n/a"
    return f"{s.sr:.1f} [{s.sr_low:.1f}, {s.sr_high:.1f}]"


def _markdown(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(str(c)) for c in col) for col in zip(header, *rows, strict=True)]
    def line(cells):
        return "| " + " | ".join(str(c).ljust(w) for c, w in zip(cells, widths, strict=True)) + " |"
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([line(header), sep, *(line(r) for r in rows)])


def _scenario_key(text: str) -> tuple[int, int]:
    n, m = text.split("v")
    return int(n), int(m)


def results_table(summaries: Sequence[Summary], title: str | None = None) -> str:
    """Table I / II: per scenario, one row per policy with MR, SR (%), the catch rate (%) and EL; 95% intervals
    beside them."""
    rows = []
    for scenario in sorted({s.scenario for s in summaries}, key=_scenario_key):
        first = True
        for s in (s for s in summaries if s.scenario == scenario):
            n, m = _scenario_key(scenario)
            rows.append([f"N^a={n}, N^o={m}" if first else "", s.policy, fmt_mr(s), fmt_sr(s), fmt_caught(s),
                         fmt_el(s), str(s.episodes)])
            first = False
    header = ["Scenario", "Method", "Mean Reward (MR)", "Success Rate % (SR) [95% CI]", "Caught % [95% CI]",
              "Episode Length (EL)", "Episodes"]
    table = _markdown(header, rows)
    return f"{title}\n\n{table}" if title else table


def generalization_table(summaries: Sequence[Summary], title: str | None = None) -> str:
    """Table III: one row per test scenario, one SR / MR / EL column group per policy."""
    policies = list(dict.fromkeys(s.policy for s in summaries))
    trained = {s.policy: s.trained_on for s in summaries}
    header = ["Test scenario"]
    for p in policies:
        suffix = f" (trained {trained[p]})" if trained[p] else ""
        header += [f"{p}{suffix} SR %", f"{p} caught %", f"{p} MR", f"{p} EL"]
    index = {(s.scenario, s.policy): s for s in summaries}
    rows = []
    for scenario in sorted({s.scenario for s in summaries}, key=_scenario_key):
        n, m = _scenario_key(scenario)
        row = [f"{n} vs. {m}"]
        for p in policies:
            s = index.get((scenario, p))
            row += [fmt_sr(s), fmt_caught(s), fmt_mr(s), fmt_el(s)] if s else ["", "", "", ""]
        rows.append(row)
    table = _markdown(header, rows)
    return f"{title}\n\n{table}" if title else table


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_results(summaries: Sequence[Summary], out_dir: str | os.PathLike, markdown: str,
                  stem: str = "results") -> dict[str, Path]:
    """Write ``{stem}.md``, ``{stem}.csv`` and ``{stem}.json`` to ``out_dir``; return their paths."""
    columns = [f.name for f in fields(Summary) if f.name != "capture_curve"]
    return write_records([s.as_dict() for s in summaries], columns, out_dir, markdown,
                         stem)


def write_records(records: Sequence[dict], columns: Sequence[str], out_dir: str | os.PathLike, markdown: str,
                  stem: str) -> dict[str, Path]:
    """Write the table ``markdown`` to ``{stem}.md``, the ``columns`` of the ``records`` to ``{stem}.csv`` and the
    whole records to ``{stem}.json`` (NaN as null) in ``out_dir``, each atomically; return their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"markdown": out / f"{stem}.md", "csv": out / f"{stem}.csv", "json": out / f"{stem}.json"}
    _atomic_write(paths["markdown"], markdown + "\n")
    tmp = paths["csv"].with_name(f".{stem}.csv.tmp-{os.getpid()}")
    with open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
        writer.writeheader()
        writer.writerows(records)
    os.replace(tmp, paths["csv"])
    payload = [{k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()} for r in records]
    _atomic_write(paths["json"], json.dumps(payload, indent=2))
    return paths

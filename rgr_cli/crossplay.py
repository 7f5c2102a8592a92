"""Cross-play: every policy of a task's team against every policy of its opponents' side, the scripted rule of each
side included, on the same seeded test episodes."""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from .config import METHOD_LABELS, Scenario
from .evaluation import evaluate
from .model import frozen_policy
from .runs import PolicyRef
from .stats import Summary
from .tables import _markdown, fmt_caught, fmt_sr, write_records


@dataclass(frozen=True)
class Player:
    """One entry of a side: a saved policy (``ref``) or the side's scripted rule (``ref=None``)."""

    label: str
    ref: PolicyRef | None = None


@dataclass(frozen=True)
class Cell:
    """The test episodes of one team player against one opponent player (``summary.policy`` is the team's)."""

    team: str
    opponent: str
    summary: Summary


def players(refs: Sequence[PolicyRef], labels: Sequence[str], team_side: bool) -> list[Player]:
    """The side's scripted rule first, then the saved policies of that side (``labels`` name them)."""
    scripted = METHOD_LABELS["greedy"] if team_side else METHOD_LABELS["scripted"]
    return [Player(scripted)] + [Player(label, ref) for ref, label in zip(refs, labels, strict=True)
                                 if ref.plays_team == team_side]


def cross_play(
    task: str,
    scenario: Scenario,
    team: Sequence[Player],
    opponents: Sequence[Player],
    episodes: int,
    n_envs: int,
    seed: int,
    max_cycles: int,
    deterministic: bool = True,
    device: str = "cpu",
    on_result: Callable[[Cell], None] | None = None,
    env_options: dict | None = None,
) -> list[Cell]:
    """Play ``episodes`` test episodes of every team player against every opponent player on ``scenario``.

    Every pair sees the same seeded initial states (:func:`~rgr_cli.evaluation.evaluate` per opponent player). A
    team policy acts as ``deterministic`` says; an opponent policy is frozen inside the env
    (:class:`sb3_rgr.FrozenPolicy`, deterministic). SR is the team's. ``env_options``: the games' task options
    beyond the scenario (:func:`~rgr_cli.evaluation.evaluate`)."""
    refs = [dataclasses.replace(t.ref, label=t.label) for t in team if t.ref is not None]
    references = ["greedy"] if any(t.ref is None for t in team) else []
    cells = []
    for o in opponents:
        opponent_policy = None if o.ref is None else frozen_policy(o.ref.model_path, device)
        report = None if on_result is None else (lambda s, o=o: on_result(Cell(s.policy, o.label, s)))
        summaries = evaluate(task, [scenario], refs, references, episodes, n_envs, seed, max_cycles,
                             deterministic=deterministic, device=device, on_result=report,
                             opponent_policy=opponent_policy, env_options=env_options)
        cells += [Cell(s.policy, o.label, s) for s in summaries]
    return cells


def _grid(cells: Sequence[Cell]) -> tuple[list[str], list[str], dict[tuple[str, str], Summary]]:
    teams = list(dict.fromkeys(c.team for c in cells))
    opponents = list(dict.fromkeys(c.opponent for c in cells))
    return teams, opponents, {(c.team, c.opponent): c.summary for c in cells}


def _matrix(cells: Sequence[Cell], title: str, fmt: Callable[[Summary], str]) -> str:
    teams, opponents, by = _grid(cells)
    rows = [[team, *(fmt(by[team, o]) for o in opponents)] for team in teams]
    return f"**{title}** (rows: the team; columns: its opponents)\n\n" + _markdown(["team \\ opponents", *opponents],
                                                                                   rows)


def _pct(value: float) -> str:
    return "-" if math.isnan(value) else f"{value:.1f}"


def cross_play_tables(cells: Sequence[Cell], title: str) -> str:
    """Markdown matrices of the cells: SR with its interval, then the catch rate and the mean time to capture on
    predator-prey, or the breaches and time-outs on defender-attacker (wins, breaches and time-outs apart)."""
    task = cells[0].summary.task if cells else ""
    parts = [f"### {title}", _matrix(cells, "SR % [95% CI]: games the team wins", fmt_sr)]
    if task == "defender-attacker":
        parts.append(_matrix(cells, "Breaches %: an attacker reached the base", lambda s: _pct(s.losses)))
        parts.append(_matrix(cells, "Time-outs %", lambda s: _pct(s.timeouts)))
        parts.append(_matrix(cells, "Attackers eliminated % (mean per game) [95% bootstrap CI]", fmt_caught))
    else:
        parts.append(_matrix(cells, "Catch rate %: prey caught per prey [95% bootstrap CI]", fmt_caught))
        parts.append(_matrix(cells, "Mean time to capture (steps, per prey caught)",
                             lambda s: "-" if math.isnan(s.time_to_capture) else f"{s.time_to_capture:.1f}"))
    return "\n\n".join(parts)


def cell_records(cells: Sequence[Cell]) -> list[dict]:
    """One flat record per cell: team, opponent and the summary's fields."""
    return [{"team": c.team, "opponent": c.opponent, **c.summary.as_dict()} for c in cells]


def write_cross_play(cells: Sequence[Cell], out_dir: str | os.PathLike, markdown: str,
                     stem: str = "cross_play") -> dict[str, Path]:
    """Write ``{stem}.md``, ``.csv`` and ``.json`` (one record per cell: team, opponent and the summary's fields)
    and the heat map ``{stem}.png`` to ``out_dir``; return their paths."""
    columns = ["team", "opponent", *(f.name for f in fields(Summary))]
    paths = write_records(cell_records(cells), columns, out_dir, markdown, stem)
    paths["figure"] = plot_cross_play(cells, Path(out_dir) / f"{stem}.png")
    return paths


def plot_cross_play(cells: Sequence[Cell], path: str | os.PathLike) -> Path:
    """A heat map of the team's SR, one row per team player and one column per opponent player, each cell
    annotated with SR and the catch rate (predator-prey) or the breaches (defender-attacker)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .plots import _save

    teams, opponents, by = _grid(cells)
    sr = np.array([[by[t, o].sr for o in opponents] for t in teams])
    fig, ax = plt.subplots(figsize=(1.8 + 1.7 * len(opponents), 1.2 + 0.7 * len(teams)))
    image = ax.imshow(sr, vmin=0, vmax=100, cmap="viridis", aspect="auto")
    for i, t in enumerate(teams):
        for j, o in enumerate(opponents):
            s = by[t, o]
            extra = f"breach {_pct(s.losses)}" if s.task == "defender-attacker" else f"caught {_pct(s.catch_rate)}"
            ax.text(j, i, f"{s.sr:.1f}\n{extra}", ha="center", va="center", fontsize=8,
                    color="black" if s.sr > 60 else "white")
    ax.set_xticks(range(len(opponents)), opponents, rotation=20, ha="right", fontsize=8)
    ax.set_yticks(range(len(teams)), teams, fontsize=8)
    ax.set_xlabel("opponents")
    ax.set_ylabel("team")
    fig.colorbar(image, ax=ax, label="team SR (%)")
    return _save(fig, path)

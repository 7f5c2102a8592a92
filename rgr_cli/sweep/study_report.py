"""``RESULTS.md`` of the reproduction study, generated from its trials' run folders (never edited by hand): Table I
beside the paper's numbers, Table III, the ablations, learning curves and a reading computed from the numbers."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..config import METHOD_LABELS, TASK_REWARDS, Scenario, parse_scenarios
from ..evaluation import generalization_scenarios
from ..tables import _markdown
from .config import Point
from .report import fmt_pm, fmt_sr, mean_row, reference_row, seed_row
from .study import STUDY_METHODS

# The paper's numbers where its (OCR) text has them: (SR %, EL or None); shared/SPEC.md.
PAPER_TABLE1 = {
    ("predator-prey", "5v2"): {"cpf-rgr": (96.2, 30.5), "transfer": (76.2, 39.8)},
    ("defender-attacker", "3v5"): {"cpf-rgr": (96.8, None)},
}
PAPER_GENERALIZATION = {("defender-attacker", "2v3", "2v4"): {"cpf-rgr": 83.2, "transfer": 82.6}}
NOT_REPORTED = "not reported"
PAPER_STAGE_STEPS = 5000 * 128 * 128


def _eval_rows(point: Point, name: str) -> list[dict[str, Any]]:
    path = Path(point.run_dir) / "eval" / f"{name}.json"
    if not path.is_file():
        return []
    return [r for r in json.loads(path.read_text()) if r["method"] not in ("greedy", "random")]


def study_rows(points: Sequence[Point]) -> dict[tuple[str, str, str], list[dict[str, Any]]]:
    """``{(task, label, scenario): per-seed rows}`` over every evaluation of every trial."""
    table: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for p in points:
        task = p.key.split("__")[0]
        for name in ("results", "stage1", "generalize"):
            for row in _eval_rows(p, name):
                table.setdefault((task, p.label, row["scenario"]), []).append(seed_row(p, row))
    return table


def _paper(task: str, scenario: str, method: str) -> str:
    value = PAPER_TABLE1.get((task, scenario), {}).get(method)
    if value is None:
        return NOT_REPORTED if method in ("cpf-rgr", "transfer") else "-"
    sr, el = value
    return f"{sr:.1f} / {el:.1f}" if el is not None else f"{sr:.1f} / {NOT_REPORTED}"


def _scenarios_of(curriculum: str) -> list[str]:
    return [str(s) for s in parse_scenarios(curriculum.replace("-", ","))]


def table_one(task: str, scenarios: Sequence[str], rows, references) -> str:
    header = ["Scenario", "Method", "Seed", "MR", "SR % [95% CI]", "EL", "Paper SR / EL"]
    body = []
    for scenario in scenarios:
        first = True
        for method in STUDY_METHODS:
            seeds = sorted(rows.get((task, METHOD_LABELS[method], scenario), []), key=lambda r: r["seed"])
            for r in [*seeds, *([mean_row(seeds)] if seeds else [])]:
                mean = r["seed"] == "mean"
                body.append([scenario if first else "", r["label"], f"**mean of {r['n_seeds']}**" if mean
                             else str(r["seed"]), fmt_pm(r["mr"], r["mr_ci"], 2), fmt_sr(r),
                             fmt_pm(r["el"], r["el_ci"], 1), _paper(task, scenario, method) if mean else ""])
                first = False
        for ref in references.get((task, scenario), []):
            body.append(["", ref["label"], "-", fmt_pm(ref["mr"], ref["mr_ci"], 2), fmt_sr(ref),
                         fmt_pm(ref["el"], ref["el_ci"], 1), "-"])
    return _markdown(header, body)


def _mean_cell(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return "-"
    m = mean_row(rows)
    return f"{fmt_sr(m)}, EL {m['el']:.1f}"


def _greedy(references, task: str, scenario: str) -> dict[str, Any] | None:
    """The greedy team's row on one scenario, if it was evaluated."""
    return next((r for r in references.get((task, scenario), []) if r["method"] == "greedy"), None)


def table_three(task: str, trained: str, test_scenarios: Sequence[str], rows, references) -> str:
    methods = [METHOD_LABELS[m] for m in STUDY_METHODS]
    header = ["Test scenario", *[f"{m} SR % (mean of seeds [95% CI]), EL" for m in methods], "Greedy SR %",
              "Paper SR % CPF-RGR / TRANSFER"]
    body = []
    for scenario in test_scenarios:
        paper = PAPER_GENERALIZATION.get((task, trained, scenario))
        greedy = _greedy(references, task, scenario)
        body.append([f"{scenario}{' (trained)' if scenario == trained else ''}",
                     *[_mean_cell(rows.get((task, m, scenario), [])) for m in methods],
                     f"{greedy['sr']:.1f}" if greedy else "-",
                     f"{paper['cpf-rgr']:.1f} / {paper['transfer']:.1f}" if paper else NOT_REPORTED])
    return _markdown(header, body)


def ablation_table(task: str, scenario: str, variants: Sequence[str], rows) -> tuple[str, list[tuple[str, dict]]]:
    header = ["Variant (CPF-RGR unless named)", "SR % per seed", "SR % mean of seeds [95% CI]", "EL mean",
              "SR - full CPF-RGR (points)"]
    full = rows.get((task, METHOD_LABELS["cpf-rgr"], scenario), [])
    full_mean = mean_row(full) if full else None
    entries = [("full CPF-RGR (stage-1 model of Table I)", METHOD_LABELS["cpf-rgr"]),
               ("no opponent graph (= TRANSFER, stage-1 model)", METHOD_LABELS["transfer"]),
               *[(v, f"{METHOD_LABELS['cpf-rgr']}, {v}") for v in variants]]
    body, means = [], []
    for name, label in entries:
        seeds = sorted(rows.get((task, label, scenario), []), key=lambda r: r["seed"])
        if not seeds:
            body.append([name, "-", "-", "-", "-"])
            continue
        m = mean_row(seeds)
        means.append((name, m))
        delta = "" if full_mean is None or label == METHOD_LABELS["cpf-rgr"] else f"{m['sr'] - full_mean['sr']:+.1f}"
        body.append([name, ", ".join(f"{r['sr']:.1f}" for r in seeds), fmt_sr(m), f"{m['el']:.1f}", delta])
    return _markdown(header, body), means


def _overlap(a: dict[str, Any], b: dict[str, Any]) -> bool:
    if math.isnan(a["sr_low"]) or math.isnan(b["sr_low"]):
        return True
    return not (a["sr_low"] > b["sr_high"] or b["sr_low"] > a["sr_high"])


def _compare(a: dict[str, Any], b: dict[str, Any]) -> str:
    gap = a["sr"] - b["sr"]
    side = "above" if gap > 0 else "below" if gap < 0 else "level with"
    sure = "the seed intervals overlap, so the order is not settled" if _overlap(a, b) else \
        "the seed intervals are disjoint"
    return f"{a['label']} {a['sr']:.1f} % is {abs(gap):.1f} points {side} {b['label']} {b['sr']:.1f} % ({sure})"


def _seed_wins(a: Sequence[dict[str, Any]], b: Sequence[dict[str, Any]]) -> str:
    """``"k of n seeds"`` on which ``a``'s SR is above ``b``'s (seeds matched by number)."""
    by_seed = {r["seed"]: r["sr"] for r in b}
    pairs = [(r["sr"], by_seed[r["seed"]]) for r in a if r["seed"] in by_seed]
    return f"{sum(x > y for x, y in pairs)} of {len(pairs)} seeds"


def reading(tasks: dict[str, list[str]], rows, ablations: dict[str, list[tuple[str, dict]]]) -> list[str]:
    """Bullets computed from the tables: orderings, margins, whether the intervals separate them."""
    bullets = []
    cpf, transfer, mlp = (METHOD_LABELS[m] for m in STUDY_METHODS)
    for task, scenarios in tasks.items():
        for scenario in scenarios:
            means = {label: mean_row(rows[(task, label, scenario)]) for label in (cpf, transfer, mlp)
                     if rows.get((task, label, scenario))}
            if cpf in means and transfer in means:
                paper = PAPER_TABLE1.get((task, scenario), {})
                said = f" (paper: {paper['cpf-rgr'][0]:.1f} vs {paper['transfer'][0]:.1f})" if len(paper) == 2 else ""
                el = "shorter" if means[cpf]["el"] < means[transfer]["el"] else \
                    "longer" if means[cpf]["el"] > means[transfer]["el"] else "as long"
                wins = _seed_wins(rows[(task, cpf, scenario)], rows[(task, transfer, scenario)])
                bullets.append(f"{task} {scenario}: {_compare(means[cpf], means[transfer])}{said}; CPF-RGR is ahead "
                               f"on {wins}; its episodes are {el} ({means[cpf]['el']:.1f} vs "
                               f"{means[transfer]['el']:.1f} steps).")
            if cpf in means and mlp in means:
                wins = _seed_wins(rows[(task, cpf, scenario)], rows[(task, mlp, scenario)])
                bullets.append(f"{task} {scenario}: {_compare(means[cpf], means[mlp])}; CPF-RGR is ahead on {wins}.")
    for task, scenarios in tasks.items():
        tests = [str(t) for t in generalization_scenarios(Scenario.parse(scenarios[0]))]
        pairs = [(mean_row(rows[(task, cpf, t)])["sr"], mean_row(rows[(task, transfer, t)])["sr"]) for t in tests
                 if rows.get((task, cpf, t)) and rows.get((task, transfer, t))]
        if pairs:
            bullets.append(f"{task} Table III: CPF-RGR's mean SR is above TRANSFER's on {sum(a > b for a, b in pairs)} "
                           f"of {len(pairs)} test scenarios around {scenarios[0]}.")
    for task, items in ablations.items():
        full = dict(items).get("full CPF-RGR (stage-1 model of Table I)")
        if full is None:
            continue
        for name, m in items:
            if name.startswith("full"):
                continue
            gap = m["sr"] - full["sr"]
            sure = "within the seed spread" if _overlap(m, full) else "outside the seed spread"
            bullets.append(f"{task} ablation '{name}': {m['sr']:.1f} % vs {full['sr']:.1f} % for the full model "
                           f"({gap:+.1f} points, {sure}).")
    return bullets


INDIVIDUAL_WORDS = "per-agent credit (own potential-based distance shaping and capture credit)"
CRITIC_WORDS = {
    "mlp": "a value function with an MLP extractor of its own",
    "graph": "a value function with a graph extractor of its own",
    "transfer": "a value function with a TRANSFER extractor of its own",
}


def trial_config(point: Point) -> dict[str, Any] | None:
    """The train.py arguments a trial recorded in its run folder (``config.json``), or None before it started."""
    path = Path(point.run_dir) / "config.json"
    return json.loads(path.read_text())["args"] if path.is_file() else None


def _lr_words(config: dict) -> str:
    """The learning rate and its schedule of a trial's recorded config (older configs: constant)."""
    words = f"lr {config['learning_rate']:g}"
    if config.get("lr_schedule", "constant") != "linear":
        return words
    start = config.get("lr_decay_from", 0.0)
    return words + (f" for the first {start:.0%} of each stage, then linearly down to 0" if start
                    else ", linearly down to 0")


def setting_differences(points: Sequence[Point], study_steps: int) -> str:
    """How the study's CPF-RGR trials differ from the paper's setting, read from the configs they recorded."""
    configs = {}
    for p in points:
        task = p.key.split("__")[0]
        config = trial_config(p) if p.method == "cpf-rgr" and not p.variant else None
        if config is not None:
            configs.setdefault(task, config)
    parts = [f"a budget {PAPER_STAGE_STEPS / study_steps:.0f}x smaller per stage"]
    for task, c in configs.items():
        reward = c.get("reward") or TASK_REWARDS[task]
        credit = INDIVIDUAL_WORDS if reward == "individual" else "team reward"
        parts.append(f"{task} trains on the {credit}")
    parts.append("entity rows that carry distance and direction; opponents read nearest-first by the LSTM")
    if configs:
        c = next(iter(configs.values()))
        parts.append("one extractor shared by the policy and the value function" if c.get("share_extractor")
                     else CRITIC_WORDS.get(c.get("critic", "graph"), "a value extractor of its own"))
        if c.get("relation_residual"):
            parts.append("a residual that adds each opponent's own encoding to the relation graph's output")
        if c.get("nearest_allies") is not None or c.get("nearest_opponents") is not None:
            parts.append(f"locality: each agent reasons over its nearest {c.get('nearest_allies')} teammates and "
                         f"{c.get('nearest_opponents')} opponents (None: all)")
        parts.append(f"hidden size {c['hidden_dim']}, {c['n_envs']} games x {c['n_steps']} steps per update, "
                     f"{c['n_epochs']} epochs of {c['n_minibatches']} minibatches, {_lr_words(c)}, "
                     f"entropy bonus {c['ent_coef']:g} (paper: 0.01)")
    return (f"What differs from the paper's setting (read from the trials' config.json): {'; '.join(parts)} "
            "(docs/cli.md says how the defaults were chosen). SR and EL are comparable with the paper's, MR is not "
            "(another reward scale).")


def generalization_figure(task: str, tests: Sequence[str], rows, references, path: Path) -> Path | None:
    """SR against the number of opponents per method (means over seeds) and the greedy team, as a PNG; None when
    no test scenario has results."""
    from types import SimpleNamespace

    from ..plots import plot_generalization

    def point(policy: str, scenario: str, row: dict[str, Any]) -> SimpleNamespace:
        return SimpleNamespace(policy=policy, scenario=scenario, sr=row["sr"], sr_low=row["sr_low"],
                               sr_high=row["sr_high"])

    points = []
    for scenario in tests:
        for method in STUDY_METHODS:
            label = METHOD_LABELS[method]
            if rows.get((task, label, scenario)):
                points.append(point(label, scenario, mean_row(rows[(task, label, scenario)])))
        greedy = _greedy(references, task, scenario)
        if greedy is not None:
            points.append(point(greedy["label"], scenario, greedy))
    return plot_generalization(points, path) if points else None


def write_study(points: Sequence[Point], references: dict[tuple[str, str], list[dict[str, Any]]], out: Path,
                command: str, study_steps: int, seeds: Sequence[int], wall_s: float, machine: str,
                variants: Sequence[str]) -> Path:
    """Write ``out`` (RESULTS.md) and, per task, a curve PNG and a generalisation PNG beside it; return ``out``."""
    from ..plots import plot_seed_bands

    rows = study_rows(points)
    refs = {key: [reference_row(r) for r in value] for key, value in references.items()}
    curricula = {p.key.split("__")[0]: p.scenario for p in points if not p.variant}
    tasks = {task: _scenarios_of(curriculum) for task, curriculum in curricula.items()}
    episodes = next((r["episodes"] for v in rows.values() for r in v), 0)
    lines = [
        "# Reproduction study: CPF-RGR, TRANSFER and MLP on the paper's tasks",
        f"Generated by `{command}` on {time.strftime('%Y-%m-%d')} from the run folders it wrote; do not edit by hand. "
        f"Total wall time {wall_s / 60:.0f} min on {machine} (two trials at a time).",
        f"Every cell: {len(seeds)} seeds ({', '.join(map(str, seeds))}), {episodes} test episodes per seed (test "
        f"seed 10000: every method and the reference teams play the same episodes). Per-seed SR intervals are Wilson "
        "intervals over the test episodes; **mean of seeds** rows give a 95 % t interval across the seeds; MR and EL "
        "are mean ± 95 % half-width. MR is the team reward (training may use another, see docs/cli.md).",
        f"Budget: {study_steps:,} env steps per curriculum stage (the paper: 5000 updates of 128 x 128 = "
        f"{PAPER_STAGE_STEPS / 1e6:.0f}M per stage). The second scenario of each task starts from the first one's "
        "weights (the paper's curriculum by model load); its row is the final model, the first scenario's row the "
        "stage-1 model.",
    ]
    for task, scenarios in tasks.items():
        lines += [f"## Table I: {task}", table_one(task, scenarios, rows, refs)]
    for task, scenarios in tasks.items():
        trained = scenarios[0]
        tests = [str(s) for s in generalization_scenarios(Scenario.parse(trained))]
        lines += [f"## Table III: {task}, the stage-1 models ({trained}) on other team sizes, unchanged",
                  table_three(task, trained, tests, rows, refs)]
        figure = generalization_figure(task, tests, rows, refs, out.with_name(f"{out.stem}_{task}_generalization.png"))
        if figure is not None:
            lines.append(f"![{task} generalisation]({figure.name}) Fig. 4 style: the stage-1 models' SR (mean of "
                         "seeds, 95 % t interval) against the number of opponents at the trained team size, beside the "
                         "greedy team (Wilson interval).")
    ablation_means = {}
    for task, scenarios in tasks.items():
        table, means = ablation_table(task, scenarios[0], variants, rows)
        ablation_means[task] = means
        lines += [f"## Ablations: {task} {scenarios[0]}, {study_steps:,} env steps (the budget of one stage)",
                  table]
    lines.append("## Learning curves")
    for task in tasks:
        groups: dict[str, dict[str, list[Path]]] = {}
        for p in points:
            if p.key.split("__")[0] != task:
                continue
            panel = f"{task}: ablations ({p.scenario})" if p.variant else f"{task}: curriculum {p.scenario}"
            groups.setdefault(panel, {}).setdefault(p.label, []).append(Path(p.run_dir))
        figure = out.with_name(f"{out.stem}_{task}_curves.png")
        try:
            plot_seed_bands(groups, figure)
            lines.append(f"![{task} curves]({figure.name}) Training SR (last 100 episodes) against env steps, mean of "
                         "seeds with the range over seeds as a band; the curriculum switches scenario halfway.")
        except ValueError:
            lines.append(f"{task}: no curves recorded.")
    lines.append("## Reading")
    lines.append("\n".join(f"- {b}" for b in reading(tasks, rows, ablation_means)))
    lines.append(setting_differences(points, study_steps))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n\n".join(lines) + "\n")
    return out

"""Learning study: `python train.py` on several seeds (and methods), then SR / EL against the greedy team.

Every run is the real `train.py` (its embedded default unless options are passed after `--`), in its own process,
`--parallel` at a time; each ends with train.py's own evaluation (1000 test episodes by default, the same seeded
episodes for every run, with the greedy and random teams). The script prints one row per run (SR with its 95 %
interval, EL, MR, wall time, the env steps its rolling training SR took to reach `--threshold` and that count
against the MLP method's run of the same seed), the mean over seeds per method, whether each run meets
`--target-sr`, and writes `summary.md` and `curves.png` (training SR against env steps, one line per run) under
the root folder.

    python studies/learning.py --seeds 0 1 2                                   # CPF-RGR pp 5v2, the default run
    python studies/learning.py --task defender-attacker --target-sr 90
    python studies/learning.py --methods transfer mlp --seeds 0 -- --total-timesteps 1000000
    python studies/learning.py --methods cpf-rgr transfer mlp --report-only    # one table of the finished runs

Runs whose folder already holds an evaluation are reused (pass --fresh to retrain). Wall times are per run; with
--parallel 2 on a 2-core machine two runs share the cores, so each is slower than it would be alone.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.machine import describe  # noqa: E402


def run_dir(root: Path, task: str, method: str, seed: int) -> Path:
    return root / f"{task}__{method}__{seed}"


def launch(folder: Path, task: str, method: str, seed: int, extra: list[str]) -> subprocess.Popen:
    folder.parent.mkdir(parents=True, exist_ok=True)
    log = open(folder.parent / f"{folder.name}.log", "w")  # noqa: SIM115 - closed with the process
    cmd = [sys.executable, "train.py", "--task", task, "--method", method, "--seed", str(seed),
           "--run-dir", str(folder), "--no-progress", *extra]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)


def wall_seconds(folder: Path) -> float | None:
    """Wall time of a finished run, start (its config.json, written first) to end (its evaluation, written last)."""
    start, end = folder / "config.json", folder / "eval" / "results.json"
    return end.stat().st_mtime - start.stat().st_mtime if start.is_file() and end.is_file() else None


def steps_to(folder: Path, threshold: float) -> int | None:
    """The env steps at the first update whose rolling training SR (the last 100 episodes) reached ``threshold``
    (``None``: never, or no progress log)."""
    from rgr_cli.plots import run_curves

    curve = run_curves(folder).get("rollout/success_rate")
    if curve is None:
        return None
    hits = np.flatnonzero(curve[1] >= threshold)
    return int(curve[0][hits[0]]) if hits.size else None


def results_of(folder: Path) -> list[dict] | None:
    path = folder / "eval" / "results.json"
    return json.loads(path.read_text()) if path.is_file() else None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="predator-prey")
    parser.add_argument("--methods", nargs="+", default=["cpf-rgr"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--parallel", type=int, default=2, help="runs at a time (one core each)")
    parser.add_argument("--root", default="runs/learning", help="where the run folders go")
    parser.add_argument("--target-sr", type=float, default=95.0, help="SR (%%) every run should reach")
    parser.add_argument("--threshold", type=float, default=0.9,
                        help="rolling training SR (0-1) whose first env step the table gives")
    parser.add_argument("--fresh", action="store_true", help="retrain runs that already have an evaluation")
    parser.add_argument("--report-only", action="store_true", help="train nothing: tabulate the finished runs")
    parser.add_argument("extra", nargs="*", help="train.py options, after --")
    args = parser.parse_args()
    root = ROOT / args.root

    jobs = [(m, s) for m in args.methods for s in args.seeds]
    todo = [(m, s) for m, s in jobs if args.fresh or results_of(run_dir(root, args.task, m, s)) is None]
    if args.report_only:
        jobs = [(m, s) for m, s in jobs if (m, s) not in todo]
        todo = []
    running: dict[tuple[str, int], subprocess.Popen] = {}
    failed = []
    while todo or running:
        while todo and len(running) < args.parallel:
            method, seed = todo.pop(0)
            folder = run_dir(root, args.task, method, seed)
            if folder.exists() and args.fresh:
                subprocess.run(["rm", "-rf", str(folder)], check=True)
            running[(method, seed)] = launch(folder, args.task, method, seed, args.extra)
        time.sleep(2)
        for key, proc in list(running.items()):
            if proc.poll() is not None:
                del running[key]
                if proc.returncode != 0:
                    failed.append(key)
                print(f"done {key[0]} seed {key[1]}: exit {proc.returncode}", flush=True)

    lines = [f"{args.task}: train.py {' '.join(args.extra) or '(default run)'}; {describe()}", "",
             f"| method | seed | SR % [95% CI] | EL | MR | wall min | SR >= target | env steps to training SR "
             f"{args.threshold:g} | vs mlp |",
             "|---|---|---|---|---|---|---|---:|---:|"]
    greedy = None
    per_method: dict[str, list[dict]] = {}
    for method, seed in jobs:
        rows = results_of(run_dir(root, args.task, method, seed))
        if rows is None:
            lines.append(f"| {method} | {seed} | failed | | | | no |")
            continue
        row = rows[0]
        greedy = greedy or next((r for r in rows if r["method"] == "greedy"), None)
        per_method.setdefault(method, []).append(row)
        wall = wall_seconds(run_dir(root, args.task, method, seed))
        ok = "yes" if row["sr"] >= args.target_sr else "no"
        reached = steps_to(run_dir(root, args.task, method, seed), args.threshold)
        mlp = None if method == "mlp" else steps_to(run_dir(root, args.task, "mlp", seed), args.threshold)
        ratio = f"{reached / mlp:.2f}x" if reached and mlp else ""
        lines.append(f"| {method} | {seed} | {row['sr']:.1f} [{row['sr_low']:.1f}, {row['sr_high']:.1f}] | "
                     f"{row['el']:.1f} | {row['mr']:.2f} | {'' if wall is None else f'{wall / 60:.1f}'} | {ok} | "
                     f"{'never' if reached is None else f'{reached:,}'} | {ratio} |")
    for method, rows in per_method.items():
        lines.append(f"| {method} | mean of {len(rows)} | {np.mean([r['sr'] for r in rows]):.1f} | "
                     f"{np.mean([r['el'] for r in rows]):.1f} | {np.mean([r['mr'] for r in rows]):.2f} | | "
                     f"{sum(r['sr'] >= args.target_sr for r in rows)}/{len(rows)} | | |")
    if greedy is not None:
        lines.append(f"| greedy (scripted) | - | {greedy['sr']:.1f} [{greedy['sr_low']:.1f}, {greedy['sr_high']:.1f}]"
                     f" | {greedy['el']:.1f} | {greedy['mr']:.2f} | | | | |")
    table = "\n".join(lines)
    print(table)
    (root / f"{args.task}__summary.md").write_text(table + "\n")
    plot(root, args.task, jobs, greedy)
    return 1 if failed else 0


def plot(root: Path, task: str, jobs: list[tuple[str, int]], greedy: dict | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rgr_cli.plots import run_curves

    fig, ax = plt.subplots(figsize=(7, 4))
    for method, seed in jobs:
        curves = run_curves(run_dir(root, task, method, seed)).get("rollout/success_rate")
        if curves is not None:
            ax.plot(curves[0] / 1e6, 100 * curves[1], label=f"{method} seed {seed}", lw=1.2)
    if greedy is not None:
        ax.axhline(greedy["sr"], color="k", ls="--", lw=1, label="greedy (test SR)")
    ax.set_xlabel("env steps (M)")
    ax.set_ylabel("training SR % (last 100 episodes)")
    ax.set_title(f"{task}: learning curves")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(root / f"{task}__curves.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())

"""Training speed of train.py's own loop: env steps/s of its updates, CPF-RGR against the MLP method, by team size.

Not a test. Every configuration is a real ``train.py`` process (its defaults plus the arguments given here, one torch
thread, no evaluation) that trains ``--updates`` PPO updates; the figure is the median of the ``time/env_steps_per_s``
column of its progress.csv after the first update (warm-up, kernel loading). The configurations run one after another
in this one call (the machine is noisy: read the ratios, which are taken inside the run). Prints a Markdown table per
scenario with the ratio to the MLP method, the per-agent-step cost against pp 5v2, and the machine.

    python bench/loop_speed.py                                   # pp 5v2 and 20v6: cpf-rgr, its paper form, mlp
    python bench/loop_speed.py --scenarios 5v2 --updates 12 -- --n-minibatches 8
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rgr_cli.config import TrainArgs  # noqa: E402
from rgr_cli.machine import describe  # noqa: E402

CONFIGS = {
    "cpf-rgr": ["--method", "cpf-rgr", "--workers", "1"],
    "cpf-rgr (paper form: no locality, LSTM)": ["--method", "cpf-rgr", "--nearest-allies", "None",
                                                "--nearest-opponents", "None", "--opponent-summary", "lstm",
                                                "--workers", "1"],
    "cpf-rgr (paper's LSTM)": ["--method", "cpf-rgr", "--opponent-summary", "lstm", "--workers", "1"],
    "cpf-rgr, 2 workers": ["--method", "cpf-rgr", "--workers", "2"],
    "transfer": ["--method", "transfer", "--workers", "1"],
    "mlp": ["--method", "mlp", "--workers", "1"],
}
"""One worker unless named: issue 19's loop targets are one core's; "2 workers" is data-parallel PPO on both."""
# Issue 19's figures of the code before it (median env steps/s, one core beside another job, train.py's defaults).
BEFORE = {("5v2", "cpf-rgr"): 684, ("5v2", "mlp"): 2413, ("20v6", "cpf-rgr"): 93, ("20v6", "mlp"): 827}


def loop_speed(scenario: str, argv: list[str], updates: int, extra: list[str], work: Path) -> float:
    """Median env steps/s of one train.py run's updates (the first one left out)."""
    n_agents, n_opponents = scenario.split("v")
    run_dir = work / f"{scenario}_{len(list(work.iterdir()))}"
    defaults = TrainArgs()
    n_envs = int(extra[extra.index("--n-envs") + 1]) if "--n-envs" in extra else defaults.n_envs
    n_steps = int(extra[extra.index("--n-steps") + 1]) if "--n-steps" in extra else defaults.n_steps
    env = {**os.environ, "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "train.py", "--agents", n_agents, "--opponents", n_opponents, *argv, "--eval-episodes", "0",
           "--no-progress", "--run-dir", str(run_dir), "--total-timesteps", str(updates * n_envs * n_steps),
           "--checkpoint-every", str(updates), *extra]
    subprocess.run(cmd, cwd=ROOT, env=env, check=True, capture_output=True)
    with open(run_dir / "progress.csv") as f:
        speeds = [float(row["time/env_steps_per_s"]) for row in csv.DictReader(f)]
    return float(np.median(speeds[1:] if len(speeds) > 1 else speeds))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenarios", nargs="+", default=["5v2", "20v6"])
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument("--updates", type=int, default=8, help="PPO updates per configuration (median of all but the "
                                                               "first)")
    parser.add_argument("extra", nargs="*", help="after --: further train.py arguments for every configuration")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="loop_speed_"))
    results: dict[tuple[str, str], float] = {}
    try:
        for scenario in args.scenarios:
            for name in args.configs:
                results[scenario, name] = loop_speed(scenario, CONFIGS[name], args.updates, args.extra, work)
                print(f"{scenario} {name}: {results[scenario, name]:.0f} env steps/s", file=sys.stderr, flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"train.py's loop, {args.updates} updates per configuration (median env steps/s of all but the first), "
          f"one torch thread, extra arguments {args.extra or 'none'}; {describe()}\n")
    print("| scenario | configuration | env steps/s | agent-steps/s | vs mlp | agent-step cost vs 5v2 | before "
          "(issue 19) |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for scenario in args.scenarios:
        n_agents = int(scenario.split("v")[0])
        for name in args.configs:
            speed = results[scenario, name]
            mlp = results.get((scenario, "mlp"))
            base = results.get(("5v2", name))
            cost = "" if base is None else f"{(base * 5) / (speed * n_agents):.2f}"
            before = BEFORE.get((scenario, name))
            print(f"| {scenario} | {name} | {speed:.0f} | {speed * n_agents:.0f} | "
                  f"{'' if mlp is None else f'{speed / mlp:.2f}'} | {cost} | "
                  f"{'' if before is None else before} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Run the benchmarks and write docs/benchmarks.md: the machine once at the top, then one section per benchmark.

Every benchmark runs in its own process with one torch thread and writes its own section (``--markdown PATH``): the
command that reproduces it, one sentence on what it measures and its tables, each ratio taken against a baseline
measured in the same run. ``make bench`` is this script with no arguments.

    python bench/report.py                                  # every benchmark, written to docs/benchmarks.md
    python bench/report.py --quick                          # a smoke run of each, the page printed, not written
    python bench/report.py --only env_throughput --out /tmp/env.md
    python bench/report.py --only swarm_cost                # that section of docs/benchmarks.md rerun, the rest kept

With ``--only``, a page that exists at ``--out`` keeps its other sections (the machine must be the page's).
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.machine import describe  # noqa: E402

BENCHMARKS: dict[str, list[str]] = {
    "env_throughput": [],
    "train_throughput": ["--n-envs", "64", "--n-steps", "64"],
    "loop_speed": ["--configs", "cpf-rgr, 2 workers", "cpf-rgr", "transfer", "mlp", "--updates", "4"],
    "profile_update": [],
    "swarm_cost": ["--n-envs", "64", "--windows", "3"],
}
"""Each benchmark's arguments in ``make bench``, sized to about 10-15 minutes on 2 cores in all."""
QUICK: dict[str, list[str]] = {
    "env_throughput": ["--quick"],
    "train_throughput": ["--quick", "--iterations", "1"],
    "loop_speed": ["--quick", "--scenarios", "5v2", "--configs", "cpf-rgr", "mlp"],
    "profile_update": ["--quick", "--n-envs", "8"],
    "swarm_cost": ["--quick", "--n-envs", "4"],
}
"""Each benchmark's smoke run (about a minute each on 2 cores)."""
DEFAULT_OUT = ROOT / "docs" / "benchmarks.md"


def command(script: str, argv: list[str]) -> str:
    """The shell command that reruns ``script`` (a file under bench/) with ``argv`` (its ``--markdown`` left out)."""
    args, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg == "--markdown":
            skip = True
        elif not arg.startswith("--markdown="):
            args.append(arg)
    return shlex.join(["python", f"bench/{Path(script).name}", *args])


def section(title: str, script: str, argv: list[str], summary: str, body: str) -> str:
    """One benchmark's section of the page: its title, the command that reproduces it, what it measures, its tables.

    :param script: the benchmark's file (``__file__``)
    :param argv: the arguments it ran with
    :param summary: one sentence on what it measures and against which baseline
    :param body: its Markdown tables and notes
    """
    return f"## {title}\n\n`{command(script, argv)}`\n\n{summary.strip()}\n\n{body.strip()}\n"


def add_markdown_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--markdown", metavar="PATH", default=None,
                        help="also write this benchmark's section of docs/benchmarks.md to PATH")


def write_section(path: str | None, text: str) -> None:
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text)


def page(machine: str, sections: list[str], minutes: float) -> str:
    """The whole page: what it is, how it was made, the machine, then the sections."""
    return "\n".join([
        "# Benchmarks",
        "",
        "Speed of the environments and of training, each figure beside a baseline measured in the same run: mpe2's "
        "`simple_tag` through SuperSuit for the environments, SB3's `MlpPolicy` and the MLP method for training. "
        f"This page is the output of `make bench` (`python bench/report.py`, {minutes:.0f} min here); every "
        "benchmark ran in its own process with one torch thread, and the command under each title reruns it alone. "
        "Absolute figures depend on the machine; the ratios are the comparison.",
        "",
        f"**Machine:** {machine}.",
        "",
        *(text.rstrip() + "\n" for text in sections),
    ]).rstrip() + "\n"


def merged(existing: str, sections: list[str], machine: str) -> str:
    """``existing`` (a page of :func:`page`) with its sections of the same titles as ``sections`` replaced (new titles
    appended), or ``ValueError`` when the page was measured on another machine."""
    if f"**Machine:** {machine}." not in existing:
        raise ValueError(f"the page was measured on another machine than this one ({machine}): rerun every benchmark")
    parts = re.split(r"(?m)^(?=## )", existing.rstrip() + "\n")
    head, old = parts[0], parts[1:]
    titles = [text.splitlines()[0] for text in old]
    for text in sections:
        title = text.splitlines()[0]
        if title in titles:
            old[titles.index(title)] = text.rstrip() + "\n\n"
        else:
            old.append(text.rstrip() + "\n\n")
    return (head + "".join(old)).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a smoke run of every benchmark; prints the page")
    parser.add_argument("--only", nargs="+", choices=list(BENCHMARKS), default=list(BENCHMARKS),
                        help="run these benchmarks only")
    parser.add_argument("--out", default=None,
                        help=f"where the page goes (default {DEFAULT_OUT.relative_to(ROOT)}; with --quick: printed)")
    args = parser.parse_args(argv)
    out = args.out or (None if args.quick else str(DEFAULT_OUT))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "WANDB_MODE": "disabled"}
    start, sections = time.monotonic(), []
    with tempfile.TemporaryDirectory(prefix="bench_") as work:
        for name in args.only:
            path = Path(work) / f"{name}.md"
            options = QUICK[name] if args.quick else BENCHMARKS[name]
            cmd = [sys.executable, str(ROOT / "bench" / f"{name}.py"), *options, "--markdown", str(path)]
            print(f"$ {command(f'{name}.py', options)}", flush=True)
            subprocess.run(cmd, cwd=ROOT, env=env, check=True)
            sections.append(path.read_text())
    text = page(describe(), sections, (time.monotonic() - start) / 60)
    if out is not None and set(args.only) != set(BENCHMARKS) and Path(out).is_file():
        text = merged(Path(out).read_text(), sections, describe())
    if out is None:
        print(text)
    else:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text)
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

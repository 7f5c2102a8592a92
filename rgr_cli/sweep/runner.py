"""Ray and Tune for ``sweep.py``: connect (or start) Ray, run the trials with a live view, restore a killed sweep,
search hyperparameters with Optuna and ASHA, and write the aggregate."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import socket
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..config import Scenario
from ..errors import CLIError
from .config import (
    POINTS_FILE,
    REFERENCES_FILE,
    SEARCH_SPACE,
    SWEEP_FILE,
    TUNE_DIR,
    WALL_FILE,
    Point,
    SweepArgs,
    grid,
    load_points,
    save_points,
    save_sweep,
    search_flags,
    sweep_dir,
    sweep_name,
)
from .trial import run_trial

INSTALL_HINT = 'Ray Tune is not installed; install it with: pip install -e ".[sweep]"'


def require_ray() -> None:
    try:
        import optuna  # noqa: F401
        import ray  # noqa: F401
        from ray import tune  # noqa: F401
    except ImportError:
        raise CLIError(INSTALL_HINT) from None


def _host_port(address: str) -> tuple[str, int] | None:
    bare = address.removeprefix("ray://")
    host, _, port = bare.rpartition(":")
    if not host or not port.isdigit():
        return None
    return host, int(port)


def connect(args: SweepArgs) -> None:
    """Start Ray on this machine, or join the cluster at ``--address`` (one error line when it is not there)."""
    import ray

    # The live view is the sweep's console; Ray's own start-up banners and Tune's tables would bury it.
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")
    quiet = dict(log_to_driver=False, logging_level=logging.ERROR, configure_logging=True)
    if args.address is None:
        ray.init(address="local", num_cpus=args.cpus or os.cpu_count(), include_dashboard=False, **quiet)
        return
    if args.address != "auto":
        target = _host_port(args.address)
        if target is None:
            raise CLIError(f"--address {args.address!r} is not auto, HOST:PORT or ray://HOST:PORT")
        try:
            socket.create_connection(target, timeout=5).close()
        except OSError as exc:
            raise CLIError(f"cannot reach the Ray cluster at {args.address}: {exc}") from None
    try:
        ray.init(address=args.address, **quiet)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise CLIError(f"cannot join the Ray cluster at {args.address}: {str(exc).splitlines()[0]}") from None


def _check_resources(args: SweepArgs) -> None:
    import ray

    total = ray.cluster_resources()
    for name, need in (("CPU", args.cpus_per_trial), ("GPU", args.gpus_per_trial)):
        if need and total.get(name, 0) < need:
            raise CLIError(f"each trial asks for {need:g} {name}, the Ray cluster has {total.get(name, 0):g}")


def _fmt_steps(n: Any) -> str:
    # Here, not in live_view, for the sweeps started before the view became a module-level class: their pickled
    # view looks this function up in this module when Tune restores them.
    return "-" if n is None else f"{int(n):,}"


def _budget(point: Point) -> int:
    from ..trainer import stage_budgets
    from .config import point_args

    return sum(stage_budgets(point_args(point)))


def _search_space():
    from ray import tune

    make = {"loguniform": tune.loguniform, "randint": lambda lo, hi: tune.randint(lo, hi + 1),
            "choice": lambda *values: tune.choice(list(values))}
    return {name: make[kind](*values) for name, (kind, *values) in SEARCH_SPACE.items()}


def _archive(args: SweepArgs) -> Path | None:
    """The ``--archive`` folder as an absolute path (trials run with another working directory)."""
    return Path(args.archive).resolve() if args.archive else None


def _tuner(args: SweepArgs, points: list[Point], root: Path):
    from ray import tune

    from .live_view import LiveView

    resources = {"cpu": args.cpus_per_trial, "gpu": args.gpus_per_trial}
    # The archive is a parameter of the trainable, not of the trials' configs: a restored Tune experiment takes the
    # trainable of this process, so it archives where this command line says.
    archive = _archive(args)
    trainable = tune.with_resources(
        tune.with_parameters(run_trial, archive=None if archive is None else str(archive)), resources)
    tune_dir = root / TUNE_DIR
    if args.resume and tune.Tuner.can_restore(str(tune_dir)):
        print(f"restoring the sweep from {tune_dir}", flush=True)
        return tune.Tuner.restore(str(tune_dir), trainable, resume_unfinished=True, resume_errored=True)
    labels = {p.key: f"{p.label} {p.scenario} seed {p.seed}" for p in points}
    budgets = {p.key: _budget(p) for p in points}
    run_config = tune.RunConfig(
        name=TUNE_DIR, storage_path=str(root), verbose=0,
        callbacks=[LiveView(labels, budgets, args.report_every)],
        failure_config=tune.FailureConfig(max_failures=0),
    )
    if not args.search:
        return tune.Tuner(
            trainable, param_space={"point": tune.grid_search([p.as_dict() for p in points])},
            tune_config=tune.TuneConfig(trial_dirname_creator=lambda t: t.config["point"]["key"],
                                        trial_name_creator=lambda t: t.config["point"]["key"]),
            run_config=run_config,
        )
    from ray.tune.schedulers import ASHAScheduler
    from ray.tune.search.optuna import OptunaSearch

    budget = budgets[points[0].key]
    grace = args.grace_steps or max(1, budget // 4)
    # ASHA stops a trial once it reaches max_t: one step past the budget lets a finished trial report its test SR.
    scheduler = ASHAScheduler(time_attr="env_steps", max_t=budget + 1, grace_period=min(grace, budget),
                              reduction_factor=2)
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    search = OptunaSearch(seed=points[0].seed)
    return tune.Tuner(
        trainable, param_space={"point": points[0].as_dict(), "hyperparameters": _search_space()},
        tune_config=tune.TuneConfig(metric="success", mode="max", search_alg=search, scheduler=scheduler,
                                    num_samples=args.num_samples, trial_name_creator=lambda t: f"trial_{t.trial_id}",
                                    trial_dirname_creator=lambda t: f"trial_{t.trial_id}"),
        run_config=run_config,
    )


def best_command(results) -> tuple[str, dict[str, Any]] | None:
    """The train.py command line of the search trial with the best test SR (finished trials only)."""
    best = None
    for result in results:
        metrics = result.metrics or {}
        if metrics.get("done") and metrics.get("test_sr") is not None:
            if best is None or metrics["test_sr"] > best[1]["test_sr"]:
                best = (result.config, metrics)
    if best is None:
        return None
    config, metrics = best
    line = " ".join(["python train.py", *config["point"]["command"], *search_flags(config["hyperparameters"])])
    return line, metrics


def sweep_points(args: SweepArgs, train_argv: list[str], root: Path) -> list[Point]:
    """The trials of the sweep; a resumed study's are the ones it saved when it started."""
    if args.study == "none":
        return grid(args, train_argv, root)
    from .study import study_points

    built = study_points(args, train_argv, root)
    saved = load_points(root) if args.resume else None
    if saved is None:
        return built
    new = sorted({p.key for p in built} - {p.key for p in saved})
    gone = sorted({p.key for p in saved} - {p.key for p in built})
    if new or gone:
        # Kept on purpose (a preset edited mid-study must not drop trials already run), but never silently.
        print(f"note: --resume keeps the {len(saved)} trials this study saved; built today it would train "
              f"{_counted(new, 'others')} instead of {_counted(gone, 'of them')}. To run today's study, move "
              f"{root / TUNE_DIR}, {root / POINTS_FILE} and {root / SWEEP_FILE} aside and start it without --resume: "
              "finished run folders are kept", file=sys.stderr, flush=True)
    return saved


def _counted(keys: list[str], noun: str, shown: int = 3) -> str:
    """``"N noun (first keys, ...)"``."""
    return f"{len(keys)} {noun} ({', '.join(keys[:shown])}{', ...' if len(keys) > shown else ''})"


def write_tables(args: SweepArgs, train_argv: list[str], points: list[Point], root: Path, wall: float) -> None:
    """The aggregate and, for a study, RESULTS.md, from the run folders as they are."""
    from .report import write_aggregate

    write_aggregate(args, train_argv, points, root, wall)
    if args.study != "none":
        write_study_results(args, train_argv, points, root, wall)


def run_sweep(args: SweepArgs, train_argv: list[str]) -> int:
    """Run (or resume) the sweep; write its aggregate; return the exit status (1 when a trial failed)."""
    from .archive import archive_sweep_files, sync_archive

    root = sweep_dir(args)
    points = sweep_points(args, train_argv, root)
    archive = _archive(args)
    if not args.report_only:
        require_ray()
        if not args.resume and (root / TUNE_DIR).exists():
            raise CLIError(f"{root} already holds a sweep; pass --resume to continue it or pick another --name")
    if archive is not None:
        sync_archive(points, root, archive)
    if args.report_only:
        write_tables(args, train_argv, points, root, WallClock(root).earlier)
        if archive is not None:
            archive_sweep_files(root, archive)
        return 0
    connect(args)
    # A sweep resumed from its archive alone (a fresh clone) has no sweep.json or points.json yet.
    if not args.resume or not (root / SWEEP_FILE).is_file():
        save_sweep(root, args, train_argv)
        if args.study != "none":
            save_points(root, points)
    if archive is not None:
        archive_sweep_files(root, archive)
    import ray

    clock = WallClock(root, archive)
    try:
        _check_resources(args)
        kind = f"search of {args.num_samples} configurations" if args.search else f"{len(points)} trials"
        print(f"sweep {sweep_name(args)}: {kind} on Ray ({ray.cluster_resources().get('CPU', 0):g} CPUs, "
              f"{args.cpus_per_trial:g} per trial) -> {root}", flush=True)
        with clock.ticking(args.report_every):
            results = _tuner(args, points, root).fit()
    finally:
        ray.shutdown()
        wall = clock.save()
    failed = [r for r in results if r.error is not None]
    for r in failed:
        key = r.config["point"]["key"] if r.config else "?"
        print(f"trial {key} failed: {str(r.error).splitlines()[-1][:300]} (log: {r.path})", file=sys.stderr)
    if args.search:
        best = best_command(results)
        if best is not None:
            print(f"best configuration (test SR {best[1]['test_sr']:.1f} %):\n  {best[0]}", flush=True)
        else:
            print("no search trial finished its budget", flush=True)
        return 1 if failed else 0
    write_tables(args, train_argv, points, root, wall)
    if archive is not None:
        archive_sweep_files(root, archive)
    return 1 if failed else 0


class WallClock:
    """The sweep's wall time over all its sittings (``wall_s.txt``): what the earlier sittings counted plus this
    one's so far. Saved every ``--report-every`` seconds while the trials run and at the end, so a sitting killed
    outright (a session that ends, a crash) still counts all but its last interval; copied into ``--archive`` as it
    goes, for a fresh clone."""

    def __init__(self, root: Path, archive: Path | None = None):
        self.path, self.archive = root / WALL_FILE, archive
        self.earlier = float(self.path.read_text()) if self.path.is_file() else 0.0
        self.start = time.monotonic()

    def save(self) -> float:
        """Write the total so far; return it in seconds."""
        total = self.earlier + time.monotonic() - self.start
        self.path.write_text(f"{total:.1f}\n")
        if self.archive is not None and self.archive.is_dir():
            shutil.copy2(self.path, self.archive / WALL_FILE)
        return total

    @contextlib.contextmanager
    def ticking(self, every_s: float) -> Iterator[None]:
        """Save every ``every_s`` seconds from a thread until the block ends (a thread, not a Tune callback: a
        restored Tune experiment brings back the callbacks it pickled, with another process's clock)."""
        stop = threading.Event()

        def tick() -> None:
            while not stop.wait(every_s):
                self.save()

        thread = threading.Thread(target=tick, name="sweep-wall-clock", daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join()


def study_command(args: SweepArgs, train_argv: list[str], root: Path) -> str:
    """The command line that runs (and, run again, resumes) the study."""
    return " ".join(["python sweep.py", "--study", args.study, "--name", root.name, "--seeds", *map(str, args.seeds),
                     *(["--study-steps", str(args.study_steps)] if args.study_steps is not None else []),
                     *(["--results", args.results] if args.results else []),
                     *(["--", *train_argv] if train_argv else [])])


def reference_summaries(points: list[Point], root: Path) -> list[dict[str, Any]]:
    """The greedy and random teams on every (scenario, episode count) a trial was tested on, played once and cached
    in ``references.json``: the same seeded test episodes as the trials'."""
    from ..evaluation import REFERENCES, evaluate
    from ..training import TEST_SEED
    from .config import point_args
    from .study_report import study_rows

    cache = root / REFERENCES_FILE
    stored = json.loads(cache.read_text()) if cache.is_file() else []
    have = {(r["task"], r["scenario"], r["episodes"]) for r in stored}
    trial_args = point_args(points[0])
    wanted = sorted({(task, scenario, r["episodes"]) for (task, _, _, scenario), v in study_rows(points).items()
                     for r in v} - have)
    for task, scenario, episodes in wanted:
        summaries = evaluate(task, [Scenario.parse(scenario)], [], REFERENCES, episodes, trial_args.eval_envs,
                             TEST_SEED, trial_args.max_cycles)
        stored += [s.as_dict() for s in summaries]
        cache.write_text(json.dumps(stored, indent=2))
    return stored


def write_study_results(args: SweepArgs, train_argv: list[str], points: list[Point], root: Path, wall: float) -> None:
    """The reference teams on every scenario of the study (once), then RESULTS.md from whatever has finished."""
    from ..machine import describe
    from .study_report import write_study

    references: dict[tuple[str, str], list[dict]] = {}
    for r in reference_summaries(points, root):
        references.setdefault((r["task"], r["scenario"]), []).append(r)
    out = Path(args.results) if args.results else root / "RESULTS.md"
    path = write_study(points, references, out, study_command(args, train_argv, root), args.study, args.seeds, wall,
                       describe())
    print(f"study written: {path}", flush=True)

"""One Ray Tune trial: one ``train.py`` run in its own folder, its progress reported to Tune after every update.

A trial is idempotent over its run folder: a folder with a finished evaluation is reported and left alone, one
with a checkpoint is resumed from it (train.py's ``--resume``: the budget still ends exact), an empty one starts.
So a sweep restarted after any crash, by Tune's restore or from scratch, continues every trial where its own
files say it stopped (:mod:`.folders`).
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .. import runs
from ..training import TEST_SEED
from .archive import archive_trial
from .config import Evaluation, search_flags
from .folders import TIMING_FILE, finished_results, trainer_state

LOG_SUFFIX = ".log"


def trial_argv(config: dict[str, Any], run_dir: Path) -> list[str]:
    """The train.py command line of a trial: its grid point's options, its sampled hyperparameters (search only)
    and its run folder."""
    return [*config["point"]["argv"], *search_flags(config.get("hyperparameters", {})), "--run-dir", str(run_dir)]


def trial_run_dir(config: dict[str, Any]) -> Path:
    """A grid trial's folder is its point's; a search trial gets a folder of its own (Tune's trial name) inside."""
    folder = Path(config["point"]["run_dir"])
    if "hyperparameters" not in config:
        return folder
    from ray import tune

    return folder / tune.get_context().get_trial_name()


def _report(metrics: dict[str, Any]) -> None:
    from ray import tune

    tune.report({k: v for k, v in metrics.items() if v is not None})


def _progress_metrics(update: dict[str, Any], budget: int) -> dict[str, Any]:
    return {
        # The budget as this trial reads its preset now (the live view's, built when the sweep first started, may be
        # older on a restored sweep).
        "env_steps": update["env_steps"], "budget": budget, "updates": update["updates"], "stage": update["stage"],
        # Tune's schedulers compare numbers: no finished episode yet counts as no success.
        "success": update["success"] if update["success"] is not None else 0.0, "return": update["return"],
        "done": False,
    }


def _final_metrics(rows: list[dict[str, Any]], run_dir: Path) -> dict[str, Any]:
    trained = rows[0]
    state = trainer_state(run_dir) or {}
    return {"env_steps": state.get("steps"), "updates": state.get("updates"), "success": trained["sr"] / 100,
            "test_sr": trained["sr"], "test_el": trained["el"], "test_mr": trained["mr"], "done": True}


def run_trial(config: dict[str, Any], archive: str | None = None, workdir: str = "") -> None:
    """Ray Tune function trainable: train (or resume, or just report) the run of ``config``.

    :param config: ``{"point": Point.as_dict(), "hyperparameters": {...}}`` (hyperparameters with --search only)
    :param archive: absolute path of the sweep's ``--archive``: the finished trial's small files are copied there
        at once, so a sweep killed later keeps them (None: no archive)
    :param workdir: absolute path of the sweep's working directory (a trial runs in another): the archive stores the
        recorded paths inside it relative to it (empty: as recorded)
    """
    from ..errors import CLIError
    from ..parsing import parse_train
    from ..trainer import stage_budgets
    from ..training import run_training

    run_dir = trial_run_dir(config)
    argv = trial_argv(config, run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    # Ray runs a trial in a folder of its own: the relative paths of the train.py options (--init-from,
    # --opponent-policy) are the sweep's, so the trial runs in the sweep's working directory.
    with open(run_dir.with_name(run_dir.name + LOG_SUFFIX), "a") as log, \
            contextlib.redirect_stdout(log), contextlib.redirect_stderr(log), \
            contextlib.chdir(workdir) if workdir else contextlib.nullcontext():
        rows = finished_results(run_dir)
        if rows is None:
            if (run_dir / runs.CONFIG).is_file():
                argv.append("--resume")
            try:
                invocation = parse_train(argv)
                budget = sum(stage_budgets(invocation.args))
                status = run_training(invocation, on_update=lambda u: _report(_progress_metrics(u, budget)))
            except CLIError as exc:
                print(f"error: {exc}", flush=True)
                raise RuntimeError(f"train.py failed for {run_dir}: {exc}") from None
            if status != 0:
                raise RuntimeError(f"train.py stopped with status {status} for {run_dir}; see its log")
            rows = finished_results(run_dir)
        evaluations = config["point"].get("evaluations", ())
        run_evaluations(evaluations, run_dir)
        if archive is not None:
            archive_trial(run_dir, evaluations, Path(archive), Path(workdir))
    if rows:
        _report(_final_metrics(rows, run_dir))


def _record_timing(run_dir: Path, name: str, seconds: float) -> None:
    """Seconds each evaluation of a trial took and the machine it ran on, in ``RUN/eval/timing.json`` (the study's
    wall-time table adds them to the training time the trainer state records)."""
    from ..machine import describe

    path = run_dir / runs.EVAL / TIMING_FILE
    timing = json.loads(path.read_text()) if path.is_file() else {}
    timing.setdefault("evaluations", {})[name] = round(seconds, 1)
    timing["machine"] = describe()
    path.write_text(json.dumps(timing, indent=2))


def run_evaluations(evaluations: Sequence[Sequence[Any]], run_dir: Path) -> None:
    """The extra evaluations of a study trial (``Point.evaluations``), each written once to ``RUN/eval/{name}.*``
    with the run's own test settings (``--eval-episodes`` capped by the evaluation's ``max_episodes``,
    ``--eval-envs``, the test seed of train.py), so a trial killed between two of them redoes only the missing."""
    from ..config import env_options, parse_scenarios
    from ..evaluation import evaluate
    from ..model import resolve_device
    from ..tables import generalization_table, results_table, write_results

    args, _ = runs.load_config(run_dir) if evaluations else (None, None)
    for evaluation in (Evaluation(*e) for e in evaluations):
        if not args.eval_episodes or (run_dir / runs.EVAL / f"{evaluation.name}.json").is_file():
            continue
        start = time.monotonic()
        episodes = min(args.eval_episodes, evaluation.max_episodes or args.eval_episodes)
        model = next((run_dir / runs.STAGES).glob(f"stage{evaluation.stage}_*.zip"))
        policy = runs.resolve_policy(str(model))
        summaries = evaluate(args.task, parse_scenarios(evaluation.scenarios), [policy], (), episodes,
                             args.eval_envs, seed=TEST_SEED, max_cycles=args.max_cycles,
                             device=resolve_device(args.device),
                             env_options=env_options(args, evaluation.stage - 1))
        title = f"{args.task}, stage {evaluation.stage} model of {run_dir.name}, {episodes} test episodes (95% CI)"
        table = generalization_table(summaries, title) if len(summaries) > 1 else results_table(summaries, title)
        write_results(summaries, run_dir / runs.EVAL, table, stem=evaluation.name)
        _record_timing(run_dir, evaluation.name, time.monotonic() - start)
        print(table, flush=True)

"""Command lines of ``train.py`` and ``evaluate.py``.

``--preset``, ``--task`` and ``--resume`` change the *defaults* of every other option (a preset's settings, a
task's tuned settings, or the resumed run's saved arguments), so they are read first and the command line is
then parsed by tyro with those defaults: explicit options always win, and ``--help`` shows the defaults that
would apply. ``--help`` lists the options in groups (:class:`~rgr_cli.config.TrainCommand`), flattened into one
:class:`~rgr_cli.config.TrainArgs` after parsing.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from pathlib import Path

import tyro

from sb3_rgr import recipes

from . import runs
from .config import (
    STRUCTURAL_FIELDS,
    TASK_NAMES,
    EvalArgs,
    EvalCommand,
    TrainArgs,
    TrainCommand,
    default_workers,
    learner_side,
    parse_opponent_pool,
    preset_defaults,
    validate_eval,
    validate_train,
)
from .errors import CLIError, parse_cli


@dataclasses.dataclass
class TrainInvocation:
    args: TrainArgs
    run_dir: Path
    name: str
    resume: bool


def _prescan(argv: Sequence[str]) -> argparse.Namespace:
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default="none")
    pre.add_argument("--task", default=None)
    pre.add_argument("--learn", default=None)
    pre.add_argument("--run-dir", "--run_dir", dest="run_dir", default=None)
    pre.add_argument("--resume", action="store_true")
    pre.add_argument("--no-resume", dest="resume", action="store_false")
    known, _ = pre.parse_known_args(list(argv))
    return known


def parse_train(argv: Sequence[str]) -> TrainInvocation:
    """Parse and validate ``train.py``'s command line; raise :class:`CLIError` on a bad one."""
    pre = _prescan(argv)
    saved: TrainArgs | None = None
    if pre.resume and "-h" not in argv and "--help" not in argv:
        run_dir = Path(pre.run_dir) if pre.run_dir else runs.newest_run()
        saved, name = runs.load_config(run_dir)
        defaults = dataclasses.replace(saved, resume=True, run_dir=str(run_dir))
    else:
        # An unknown --task is left to tyro, whose message names the choices.
        task = pre.task if pre.task in TASK_NAMES else None
        sides = recipes.SIDES[task or "predator-prey"]
        learn = pre.learn if pre.learn in sides and pre.learn != sides[0] else None
        defaults = preset_defaults(pre.preset, task=task, learn=learn)
    args = parse_cli(lambda a: tyro.cli(TrainCommand, args=a, default=TrainCommand.of(defaults), prog="train.py",
                                        config=(tyro.conf.OmitArgPrefixes,)).flat(), argv)
    if saved is not None:
        changed = [f for f in STRUCTURAL_FIELDS if getattr(args, f) != getattr(saved, f)]
        if changed:
            f = changed[0]
            raise CLIError(
                f"--{f.replace('_', '-')} cannot change on --resume (the run has {getattr(saved, f)!r}, "
                f"got {getattr(args, f)!r}); start a new run instead"
            )
    from .parallel import launched

    launch = launched()
    if launch is not None:  # torchrun: the launcher's processes are the workers
        if args.workers not in (None, launch[1]):
            raise CLIError(f"--workers {args.workers}: torchrun started {launch[1]} processes; drop --workers")
        args = dataclasses.replace(args, workers=launch[1])
    if args.workers is None:
        args = dataclasses.replace(args, workers=default_workers(args))
    validate_train(args)
    if args.opponent_policy is not None:
        check_opponent_policy(args)
    if saved is None:
        name = runs.run_name(args)
        run_dir = Path(args.run_dir) if args.run_dir else runs.RUNS_ROOT / name
    return TrainInvocation(args, run_dir, name, saved is not None)


def check_opponent_policy(args: TrainArgs) -> None:
    """Every model of ``--opponent-policy`` must play the other side of the run's task."""
    learner = learner_side(args)
    other = next(side for side in recipes.SIDES[args.task] if side != learner)
    for target, _ in parse_opponent_pool(args.opponent_policy):
        if target is None:
            continue
        ref = runs.resolve_policy(target)
        plays = ref.side or recipes.SIDES[ref.task][0]
        if ref.task != args.task:
            raise CLIError(f"--opponent-policy {target} plays {ref.task}, not {args.task}")
        if plays != other:
            raise CLIError(f"--opponent-policy {target} plays the {plays}; the {learner} learn against a policy of "
                           f"the {other}")


def parse_eval(argv: Sequence[str]) -> EvalArgs:
    """Parse and validate ``evaluate.py``'s command line; raise :class:`CLIError` on a bad one."""
    args = parse_cli(lambda a: tyro.cli(EvalCommand, args=a, prog="evaluate.py",
                                        config=(tyro.conf.OmitArgPrefixes,)).flat(), argv)
    validate_eval(args)
    return args

"""What ``train.py`` does once its command line is parsed: train (or resume) one run, then evaluate it.

``sweep.py`` runs every trial through :func:`run_training` too, so a trial of a sweep and ``python train.py`` with
the same options are the same run.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .config import TrainArgs, stage_label, stage_mixes
from .errors import CLIError
from .parsing import TrainInvocation
from .stats import Summary

TEST_SEED = 10_000
"""Seed of the test episodes after training (distinct from every training seed): every run of a scenario, and
every reference team, plays the same episodes."""


def run_training(invocation: TrainInvocation, on_update: Callable[[dict[str, Any]], None] | None = None) -> int:
    """Train the run of ``invocation`` to its budget and print its evaluation table; return the exit status.

    :param invocation: the parsed command line (``rgr_cli.parsing.parse_train``)
    :param on_update: called after every PPO update with the trainer's progress (see ``Trainer``)
    """
    args = invocation.args
    import torch as th

    if args.torch_threads:
        th.set_num_threads(args.torch_threads)

    from . import runs
    from .checkpoints import CheckpointError, CheckpointManager
    from .guards import NonFiniteError
    from .parallel import data_parallel, join_launched_group, launched, share_invocation
    from .trainer import Trainer, stage_budgets

    launch = launched()
    if launch is not None:
        join_launched_group()
        invocation = share_invocation(invocation)
        if launch[0] > 0:
            return _run_launched_rank(invocation, launch[0])

    run_dir = invocation.run_dir
    manager = CheckpointManager(run_dir / runs.CHECKPOINTS, args.keep_checkpoints)
    resume_from = None
    if invocation.resume:
        try:
            resume_from = manager.latest()
        except CheckpointError as exc:
            raise CLIError(str(exc)) from None
        if resume_from is None:
            print(f"{run_dir} has no checkpoint yet: starting it from the beginning", flush=True)
    elif manager.list():
        raise CLIError(f"{run_dir} already holds checkpoints; pass --resume to continue it or pick another --run-dir")

    run_dir.mkdir(parents=True, exist_ok=True)
    runs.save_config(run_dir, args, invocation.name)
    stages = " -> ".join(stage_label(mix) for mix in stage_mixes(args))
    to_train = sum(stage_budgets(args)[args.start_stage - 1:])
    print(f"run {invocation.name}: {args.method} on {args.task} {stages}, {to_train} env steps, "
          f"{args.n_envs} games x {args.n_steps} steps per update -> {run_dir}", flush=True)
    trainer = Trainer(args, run_dir, invocation.name, resume_from, on_update=on_update)
    try:
        with data_parallel(args, run_dir, invocation.name, resume_from):
            final = trainer.run()
    except NonFiniteError as exc:
        last = manager.list()
        kept = f"; the last good checkpoint is {last[-1].path}" if last else ""
        print(f"error: training stopped: {exc}{kept}", file=sys.stderr)
        return 1
    except CheckpointError as exc:
        raise CLIError(str(exc)) from None
    print(f"final model: {final} ({trainer.state.steps} env steps, {trainer.state.updates} updates, "
          f"{trainer.state.elapsed_s / 60:.1f} min)", flush=True)
    evaluate_after_training(args, run_dir)
    return 0


def _run_launched_rank(invocation: TrainInvocation, rank: int) -> int:
    """A rank above 0 of a launched group: its share of rank 0's run (it writes nothing), resumed from rank 0's
    checkpoint where rank 0 resumes (a file every rank must see)."""
    import torch.distributed as dist

    from . import runs
    from .checkpoints import CheckpointManager
    from .trainer import Trainer

    args = invocation.args
    manager = CheckpointManager(invocation.run_dir / runs.CHECKPOINTS, args.keep_checkpoints)
    resume_from = manager.latest() if invocation.resume else None
    try:
        Trainer(args, invocation.run_dir, invocation.name, resume_from, rank=rank).run()
    finally:
        dist.destroy_process_group()
    return 0


def evaluate_after_training(args: TrainArgs, run_dir: Path) -> list[Summary]:
    """The Table I block of the final scenario: the trained policy beside the greedy and random teams, printed and
    written to ``RUN/eval/results.{md,csv,json}`` (nothing when ``--eval-episodes 0``)."""
    if not args.eval_episodes:
        return []
    from . import runs
    from .config import env_options, team_learns
    from .evaluation import OPPONENT_REFERENCES, REFERENCES, evaluate
    from .model import resolve_device, side_kwargs
    from .tables import results_table, write_results

    policy = runs.resolve_policy(str(run_dir))
    print(f"evaluating {policy.model_path} on {policy.trained_on}: {args.eval_episodes} episodes each ...",
          flush=True)
    references = REFERENCES if team_learns(args) else OPPONENT_REFERENCES
    summaries = evaluate(
        args.task, [policy.trained_on], [policy], references, args.eval_episodes, args.eval_envs,
        seed=TEST_SEED, max_cycles=args.max_cycles, device=resolve_device(args.device), **side_kwargs(args),
        env_options=env_options(args),
    )
    side = "" if team_learns(args) else f", {args.learn} learning (SR: games the {args.learn} win)"
    if args.opponent_policy is not None:
        side += f", against {args.opponent_policy}"
    table = results_table(summaries, title=f"{args.task}{side}, {args.eval_episodes} test episodes (95% CI)")
    paths = write_results(summaries, run_dir / runs.EVAL, table)
    print(table)
    print(f"written: {paths['markdown']}, {paths['csv']}, {paths['json']}")
    return summaries

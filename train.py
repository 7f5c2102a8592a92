"""Train CPF-RGR, TRANSFER or the MLP baseline on predator-prey or defender-attacker, then print the MR / SR / EL table.

    python train.py                                   # CPF-RGR, predator-prey 5v2, about 30 minutes on CPU
    python train.py --method transfer --task defender-attacker --agents 3 --opponents 5
    python train.py --preset paper-predator-prey      # the paper's curriculum 5v2 -> ... -> 20v6
    python train.py --run-dir runs/x --resume         # continue a killed run from its newest checkpoint
    python train.py --help                            # every option
"""

from __future__ import annotations

import sys

from rgr_cli.errors import CLIError, exit_on_error


def main(argv: list[str] | None = None) -> int:
    from rgr_cli.parsing import parse_train

    invocation = parse_train(sys.argv[1:] if argv is None else argv)
    args = invocation.args

    import torch as th

    if args.torch_threads:
        th.set_num_threads(args.torch_threads)

    from rgr_cli import runs
    from rgr_cli.checkpoints import CheckpointError, CheckpointManager
    from rgr_cli.config import stages_of
    from rgr_cli.guards import NonFiniteError
    from rgr_cli.trainer import Trainer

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
    stages = " -> ".join(str(s) for s in stages_of(args))
    print(f"run {invocation.name}: {args.method} on {args.task} {stages}, {sum_budget(args)} env steps, "
          f"{args.n_envs} games x {args.n_steps} steps per update -> {run_dir}", flush=True)
    trainer = Trainer(args, run_dir, invocation.name, resume_from)
    try:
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
    return evaluate_after_training(args, run_dir)


def sum_budget(args) -> int:
    from rgr_cli.trainer import stage_budgets

    return sum(stage_budgets(args))


def evaluate_after_training(args, run_dir) -> int:
    """The Table I block of the final scenario: the trained policy beside the greedy and random teams."""
    if not args.eval_episodes:
        return 0
    from rgr_cli import runs
    from rgr_cli.evaluation import REFERENCES, evaluate
    from rgr_cli.model import resolve_device
    from rgr_cli.tables import results_table, write_results

    policy = runs.resolve_policy(str(run_dir))
    print(f"evaluating {policy.model_path} on {policy.trained_on}: {args.eval_episodes} episodes each ...",
          flush=True)
    summaries = evaluate(
        args.task, [policy.trained_on], [policy], REFERENCES, args.eval_episodes, args.eval_envs,
        seed=10_000, max_cycles=args.max_cycles, device=resolve_device(args.device),
    )
    table = results_table(summaries, title=f"{args.task}, {args.eval_episodes} test episodes (95% CI)")
    paths = write_results(summaries, run_dir / runs.EVAL, table)
    print(table)
    print(f"written: {paths['markdown']}, {paths['csv']}, {paths['json']}")
    return 0


if __name__ == "__main__":
    exit_on_error(main)

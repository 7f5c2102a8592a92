"""Self-play: both sides of a task train by turns, each against a pool of the other side's snapshots and its
scripted rule, as a sequence of ordinary runs (phases) under one run folder.

Generation ``g`` of ``G`` trains the team for its share of the budget against a pool of the opponents' snapshots of
generations ``0 .. g-1`` and their scripted rule, then the opponents against the team's snapshots ``0 .. g`` and the
team's scripted rule. Each phase starts from its side's previous snapshot (a fresh optimiser), draws one pool
member per game at every reset (:class:`envs.OpponentPool`), and is a run folder of its own,
``RUN/phases/g{g}_{side}``, with its checkpoints: a killed self-play run resumes inside the phase it was in.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from sb3_rgr import recipes

from . import runs
from .config import TrainArgs, train_defaults
from .parsing import TrainInvocation

PHASES = "phases"

RUN_FIELDS = ("seed", "device", "workers", "torch_threads", "backend", "checkpoint_every", "keep_checkpoints",
              "progress", "n_envs", "n_steps", "max_cycles", "agents", "opponents", "method", "track", "wandb_project",
              "wandb_entity", "wandb_group", "gif_every")
"""The options a self-play run gives both sides' phases; the rest of the opponents' options are their defaults."""


@dataclasses.dataclass(frozen=True)
class Phase:
    """One turn of one side: its run folder, options and the snapshot it ends with."""

    generation: int
    side: str
    args: TrainArgs

    @property
    def name(self) -> str:
        return f"g{self.generation}_{self.side}"


def phase_budget(args: TrainArgs) -> int:
    """Env steps of one phase: each side trains ``--total-timesteps`` in all, in whole rollouts of the games."""
    per_phase = args.total_timesteps // recipes.SELF_PLAY.generations
    return max(args.n_envs, per_phase // args.n_envs * args.n_envs)


def pool_text(snapshots: list[Path], scripted_share: float) -> str:
    """The ``--opponent-policy`` pool of the other side: its scripted rule at ``scripted_share``, every snapshot
    sharing the rest evenly (the scripted rule alone before the first snapshot)."""
    if not snapshots:
        return "scripted"
    return ",".join([f"scripted={scripted_share:g}", *(str(path) for path in snapshots)])


def phases(args: TrainArgs, run_dir: Path, name: str | None = None) -> list[Phase]:
    """Every phase of the self-play run ``args`` in ``run_dir``, in the order they train (with ``--track``, in the
    W&B group ``--wandb-group``, else ``name``)."""
    team, opponents = recipes.SIDES[args.task]
    settings = recipes.SELF_PLAY
    budget = phase_budget(args)
    shared = {field: getattr(args, field) for field in RUN_FIELDS}
    shared["wandb_group"] = args.wandb_group or name
    bases = {team: dataclasses.replace(args, self_play=False, wandb_group=shared["wandb_group"]),
             opponents: dataclasses.replace(train_defaults(args.task, opponents), **shared)}
    snapshots: dict[str, list[Path]] = {team: [], opponents: []}
    out = []
    for g in range(settings.generations):
        for side, other in ((team, opponents), (opponents, team)):
            folder = run_dir / PHASES / f"g{g}_{side}"
            previous = snapshots[side][-1] if snapshots[side] else None
            phase_args = dataclasses.replace(
                bases[side], learn=None if side == team else side, total_timesteps=budget, eval_episodes=0,
                opponent_policy=pool_text(snapshots[other], settings.scripted_share), run_dir=str(folder),
                init_from=None if previous is None else str(previous), resume=False, self_play=False,
                seed=args.seed + 100 * g + (0 if side == team else 50),
            )
            out.append(Phase(g, side, phase_args))
            snapshots[side].append(folder / runs.MODEL)
    return out


def run_self_play(invocation: TrainInvocation) -> int:
    """Train every phase of a self-play run in turn (skipping the finished ones, resuming the one a kill cut), then
    cross-play the last snapshots of both sides and the scripted rules; return the exit status."""
    from .errors import CLIError
    from .training import run_training

    args, run_dir = invocation.args, invocation.run_dir
    if not invocation.resume and (run_dir / PHASES).is_dir():
        raise CLIError(f"{run_dir} already holds self-play phases; pass --resume to continue it or pick another "
                       "--run-dir")
    run_dir.mkdir(parents=True, exist_ok=True)
    runs.save_config(run_dir, args, invocation.name)
    plan = phases(args, run_dir, invocation.name)
    print(f"self-play {invocation.name}: {args.method} on {args.task}, {len(plan)} phases of {phase_budget(args)} "
          f"env steps, {recipes.SELF_PLAY.generations} per side -> {run_dir}", flush=True)
    for i, phase in enumerate(plan):
        folder = Path(phase.args.run_dir)
        if (folder / runs.MODEL).is_file() and (folder / runs.CONFIG).is_file():
            continue
        print(f"[self-play {i + 1}/{len(plan)}] generation {phase.generation + 1}: the {phase.side} learn against "
              f"{phase.args.opponent_policy}", flush=True)
        resume = (folder / runs.CHECKPOINTS).is_dir() and any((folder / runs.CHECKPOINTS).iterdir())
        status = run_training(TrainInvocation(phase.args, folder, f"{invocation.name}-{phase.name}", resume))
        if status:
            return status
    evaluate_self_play(args, run_dir, plan, invocation.name)
    return 0


def evaluate_self_play(args: TrainArgs, run_dir: Path, plan: list[Phase], name: str) -> None:
    """Cross-play of the scripted rules and the last snapshot of each side on the run's scenario, written to
    ``RUN/eval/cross_play.*`` and, with ``--track``, logged to a W&B run of the group (nothing when
    ``--eval-episodes 0``)."""
    if not args.eval_episodes:
        return
    from .config import env_options, stages_of
    from .crossplay import Player, cell_records, cross_play, cross_play_tables, players, write_cross_play
    from .model import resolve_device
    from .training import TEST_SEED

    team_side = recipes.SIDES[args.task][0]
    last = {phase.side: Path(phase.args.run_dir) for phase in plan}
    refs = [runs.resolve_policy(str(last[side]), task=args.task) for side in recipes.SIDES[args.task]]
    labels = [f"self-play {side}" for side in recipes.SIDES[args.task]]
    scenario = stages_of(args)[0]
    team: list[Player] = players(refs, labels, True)
    opponents: list[Player] = players(refs, labels, False)
    cells = cross_play(args.task, scenario, team, opponents, args.eval_episodes, args.eval_envs, TEST_SEED,
                       args.max_cycles, device=resolve_device(args.device), env_options=env_options(args))
    table = cross_play_tables(cells, f"{args.task} {scenario}: self-play, the {team_side} in rows, "
                              f"{args.eval_episodes} test episodes per pair")
    paths = write_cross_play(cells, run_dir / runs.EVAL, table)
    print(table)
    print(f"written: {', '.join(str(p) for p in paths.values())}")
    if args.track:
        from .tracking import Tracker

        tracker = Tracker(run_dir, f"{name}-cross-play", dataclasses.asdict(args), [args.task, "self-play"],
                          args.wandb_project, args.wandb_entity, resume=False, group=args.wandb_group or name)
        try:
            tracker.log_cross_play(paths["figure"], cell_records(cells))
        finally:
            tracker.finish()

"""The training loop of ``train.py``: curriculum stages, exact budgets, checkpoints, resume, logging.

Each PPO update is one ``model.learn`` call with ``reset_num_timesteps=False``: SB3 collects one rollout and
trains on it, and between updates this loop checks for non-finite numbers, logs one row (the rollout's
episode statistics with the losses of training on it), writes checkpoints, ends stages and renders GIFs.
Budgets are environment steps (one step of one game); a stage whose budget is not a whole number of
rollouts ends with a shorter rollout, so every stage (and the run) ends on its budget exactly.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.utils import ConstantSchedule

from sb3_rgr import recipes

from . import runs
from .checkpoints import CheckpointError, CheckpointManager, atomic_write_bytes, model_archive
from .config import (
    METHOD_LABELS,
    Scenario,
    TrainArgs,
    env_options,
    init_model_path,
    learner_scenario,
    learning_rate_at,
    parse_stage_steps,
    rank_scenario,
    reward_of,
    stage_label,
    stage_mixes,
    stages_of,
    worker_count,
)
from .errors import CLIError
from .guards import check_losses, check_model, check_step
from .media import record_episode_gif
from .model import build_model, make_env, resize_rollout, resolve_device, side_kwargs
from .progress import Progress
from .rollout import model_policy
from .runlog import RunLogger


def stage_budgets(args: TrainArgs) -> list[int]:
    """Environment steps of each curriculum stage.

    ``--stage-steps`` gives them one by one; else ``--total-timesteps`` is split as evenly as possible in multiples
    of ``--n-envs`` (every VecEnv step advances all games at once); otherwise every stage gets
    ``--updates-per-stage`` full rollouts. Stages before ``--start-stage`` keep their budget here but are not run.
    """
    n_stages = len(stages_of(args))
    if args.stage_steps:
        return parse_stage_steps(args.stage_steps)
    if args.total_timesteps is not None:
        quanta = args.total_timesteps // args.n_envs
        return [(quanta // n_stages + (1 if s < quanta % n_stages else 0)) * args.n_envs for s in range(n_stages)]
    assert args.updates_per_stage is not None
    return [args.updates_per_stage * args.n_envs * args.n_steps] * n_stages


@dataclass
class TrainerState:
    """What a checkpoint records about the run beyond the model (all counts in environment steps)."""

    stage: int = 0
    steps: int = 0
    stage_start: int = 0
    stage_updates: int = 0
    updates: int = 0
    stage_done: bool = False
    elapsed_s: float = 0.0
    history: list[dict[str, Any]] = field(default_factory=list)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainerState:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


class _StepCallback(BaseCallback):
    """Checks every VecEnv step for non-finite observations / rewards and advances the progress bar."""

    def __init__(self, progress: Progress, n_games: int, where: Callable[[], str]):
        super().__init__()
        self.progress, self.n_games, self.where = progress, n_games, where

    def _on_step(self) -> bool:
        check_step(self.locals["new_obs"], np.asarray(self.locals["rewards"]), self.where())
        self.progress.advance(self.n_games)
        return True


def _load_other_size(path: Path, model):
    """``model`` (built for another team size than the checkpoint ``path``) with its weights and optimizer state."""
    from stable_baselines3.common.save_util import load_from_zip_file

    from sb3_rgr import load_into

    load_into(model, path)
    _, params, _ = load_from_zip_file(path, device=model.device)
    model.policy.optimizer.load_state_dict(params["policy.optimizer"])
    return model


def _agreed(flag: bool) -> bool:
    """Rank 0's ``flag`` on every data-parallel rank (a stage ends on all of them at the same update)."""
    import torch as th
    import torch.distributed as dist

    value = th.tensor([float(flag)], device="cpu")
    dist.broadcast(value, src=0)
    return bool(value.item())


class Trainer:
    """Runs (or resumes) the training described by ``args`` in ``run_dir``.

    :param args: validated arguments
    :param run_dir: the run folder (created)
    :param name: the run name
    :param resume_from: ``(checkpoint path, trainer state)`` of a resumed run
    :param rank: this process's rank among ``args.workers`` data-parallel processes (``torch.distributed`` is set
        up by the caller); rank 0 writes the run folder, the others only train
    :param on_update: called after every PPO update with ``{"env_steps", "updates", "stage", "success" (rolling
        success fraction, ``None`` before the first finished episode), "return" (mean episode return of the last
        100 episodes, or ``None``), "checkpoint" (path written by this update, or ``None``), "done" (last update of
        the run)}``; ``sweep.py`` reports these to Ray Tune
    """

    def __init__(self, args: TrainArgs, run_dir: Path, name: str,
                 resume_from: tuple[Path, dict[str, Any]] | None = None,
                 on_update: Callable[[dict[str, Any]], None] | None = None, rank: int = 0):
        self.args, self.run_dir, self.name = args, run_dir, name
        self.rank, self.world = rank, worker_count(args)
        self.on_update = on_update
        self.stages = stages_of(args)
        self.budgets = stage_budgets(args)
        self.device = "cpu" if self.world > 1 else resolve_device(args.device)
        self.resume_from = resume_from
        self.first_stage = args.start_stage - 1
        # A run that skips stages starts as if the stage before its first had just ended.
        fresh = TrainerState(stage=self.first_stage - 1, stage_done=True) if self.first_stage else TrainerState()
        self.state = TrainerState.from_dict(resume_from[1]) if resume_from else fresh
        self.checkpoints = CheckpointManager(run_dir / runs.CHECKPOINTS, args.keep_checkpoints, warn=self._say)
        self.progress = Progress(sum(self.budgets[self.first_stage:]), self.state.steps,
                                 enabled=args.progress and rank == 0)
        self.tracker = None
        self.model = None
        self._clock = time.monotonic()

    def _say(self, message: str) -> None:
        if self.rank == 0:
            self.progress.write(message)

    def _trainer_state(self, scenario: Scenario) -> dict[str, Any]:
        self.state.elapsed_s += time.monotonic() - self._clock
        self._clock = time.monotonic()
        return {
            **dataclasses.asdict(self.state), "scenario": str(scenario), "task": self.args.task,
            "method": self.args.method, "run_name": self.name, "args": dataclasses.asdict(self.args),
        }

    def _stage_path(self, s: int) -> Path:
        return self.run_dir / runs.STAGES / f"stage{s + 1}_{self.stages[s]}.zip"

    def _start_tracking(self) -> None:
        from .tracking import Tracker

        scenario_tags = [str(s) for s in self.stages]
        tags = [self.args.task, self.args.method, *scenario_tags, f"seed{self.args.seed}"]
        self.tracker = Tracker(self.run_dir, self.name, dataclasses.asdict(self.args), tags,
                               self.args.wandb_project, self.args.wandb_entity, resume=self.resume_from is not None,
                               group=self.args.wandb_group)
        self._say(f"W&B: {self.tracker.mode} ({self.tracker.why})")

    def run(self) -> Path:
        """Train every remaining stage; return the final model's path (``RUN/model.zip``)."""
        if self.rank:
            return self._run_worker()
        if self.args.track:
            self._start_tracking()
        # Whatever an earlier process logged after the checkpoint (everything, for a fresh run) is dropped.
        resume_step = self.state.steps + 1 if self.resume_from else 0
        logger = RunLogger(self.run_dir / runs.TENSORBOARD, self.run_dir / runs.PROGRESS, resume_step)
        exit_code = 1
        try:
            if self.resume_from is None and self.first_stage:
                # The skipped stages' result is --init-from: it becomes the stage file the next stage starts from.
                stage_file = self._stage_path(self.first_stage - 1)
                stage_file.parent.mkdir(parents=True, exist_ok=True)
                atomic_write_bytes(stage_file, init_model_path(self.args).read_bytes())
            if self.resume_from is not None and self.state.stage_done:
                # Killed between a stage's last checkpoint and its stage file: that checkpoint is the stage file.
                stage_file = self._stage_path(self.state.stage)
                if not stage_file.is_file():
                    stage_file.parent.mkdir(parents=True, exist_ok=True)
                    atomic_write_bytes(stage_file, self.resume_from[0].read_bytes())
            for s in self._remaining_stages():
                self._run_stage(s, logger)
            final = self.run_dir / runs.MODEL
            atomic_write_bytes(final, self._stage_path(len(self.stages) - 1).read_bytes())
            exit_code = 0
            return final
        finally:
            self.progress.close()
            logger.close()
            if self.tracker is not None:
                self.tracker.finish(exit_code)

    def _run_worker(self) -> Path:
        """Rank > 0: the same stages and updates as rank 0, on its own games, writing nothing."""
        from stable_baselines3.common.logger import Logger

        for s in self._remaining_stages():
            self._run_stage(s, Logger(folder=None, output_formats=[]))
        return self.run_dir / runs.MODEL

    def _remaining_stages(self) -> range:
        return range(self.state.stage + (1 if self.state.stage_done else 0), len(self.stages))

    def _run_stage(self, s: int, logger: RunLogger) -> None:
        args, scenario, budget = self.args, self.stages[s], self.budgets[s]
        written = stage_label(stage_mixes(args)[s])
        label = f"stage {s + 1}/{len(self.stages)} {written}" if len(self.stages) > 1 else written
        if args.learn not in (None, recipes.SIDES[args.task][0]):
            label = f"{args.learn} {label}"
        self.progress.set_stage(label)
        resuming = self.resume_from is not None and s == self.state.stage and not self.state.stage_done
        seed = args.seed + 1000 * s + (self.state.updates if resuming else 0) + 7919 * self.rank
        # Each data-parallel rank plays its share of the games (of its own size with --rank-scenarios) and builds its
        # minibatches from them.
        local = dataclasses.replace(args, n_envs=args.n_envs // self.world)
        mine = rank_scenario(args, s, self.rank)
        env = make_env(args.task, mine, local.n_envs, seed, args.max_cycles, args.backend, reward=reward_of(args),
                       gamma=args.gamma, **side_kwargs(args, seed), **env_options(args, s))
        if resuming:
            from sb3_rgr import RGRPPO

            path = self.resume_from[0]
            try:
                model = RGRPPO.load(path, env=env, device=self.device) if mine == scenario else \
                    _load_other_size(path, build_model(local, env, mine, seed, self.device, s))
            except Exception as exc:  # whatever SB3 / torch raise on a bad archive, name the file
                raise CheckpointError(path, f"RGRPPO.load failed: {type(exc).__name__}: {exc}") from exc
            model.set_random_seed(seed)
            self._say(f"resumed {label} from {path} at {self.state.steps} env steps")
        else:
            model = build_model(local, env, mine, seed, self.device, s)
            # The other ranks take rank 0's weights below (the stage files are rank 0's to write).
            source = self._stage_path(s - 1) if s > 0 else init_model_path(args)
            if source is not None and self.rank == 0:
                from sb3_rgr import load_into

                try:
                    load_into(model, source)
                except ValueError as exc:
                    raise CLIError(f"cannot start {label} from {source}: {exc}") from None
                self._say(f"{label}: initialised from {source}")
            self.state = dataclasses.replace(self.state, stage=s, stage_start=self.state.steps, stage_updates=0,
                                             stage_done=False)
        if self.world > 1:
            from sb3_rgr.rgr_ppo.data_parallel import broadcast_parameters, gradient_averager

            broadcast_parameters(model.policy)
            model.gradient_reducer = gradient_averager(model.policy)
        self.model = model
        model.set_logger(logger)
        start, n_agents, world = self.state.stage_start, learner_scenario(args, mine).n_agents, self.world
        # SB3 counts this rank's agent rows; the logs count environment steps (all ranks') from the start of the run.
        base_steps, base_rows = self.state.steps, model.num_timesteps
        logger.to_env_steps = lambda rows: base_steps + (rows - base_rows) // n_agents * world
        callback = _StepCallback(self.progress, args.n_envs, lambda: f"at {self.progress.done} env steps ({label})")
        full_steps = args.n_steps

        while self.state.steps - start < budget:
            remaining = budget - (self.state.steps - start)
            n_steps = min(full_steps, remaining // args.n_envs)
            resize_rollout(model, n_steps)
            logger.record("curriculum/stage", s + 1)
            logger.record("curriculum/scenario", str(scenario), exclude="tensorboard")
            logger.record("time/updates", self.state.updates + 1)
            model.lr_schedule = ConstantSchedule(learning_rate_at(args, (self.state.steps - start) / budget, s))
            t0 = time.monotonic()
            model.learn(n_steps * model.n_envs, callback=callback, reset_num_timesteps=False, log_interval=None)
            dt = time.monotonic() - t0
            where = f"after update {self.state.updates + 1} ({label}, {self.state.steps + n_steps * args.n_envs} "\
                    "env steps)"
            check_losses(logger.name_to_value, where)
            check_model(model, where)
            self.state.steps += n_steps * args.n_envs
            self.state.updates += 1
            self.state.stage_updates += 1
            logger.record("time/env_steps_per_s", n_steps * args.n_envs / dt)
            # One row per update: this rollout's episode statistics with the losses of training on it.
            if self.rank == 0:
                model.dump_logs()
            success = self._rolling_success(model)
            self.progress.set_success(success)
            finished = self.state.steps - start >= budget
            if (args.stage_until_success is not None and success is not None
                    and len(model.ep_success_buffer) == model.ep_success_buffer.maxlen
                    and success >= args.stage_until_success):
                self._say(f"{label}: success rate {100 * success:.1f}% >= {100 * args.stage_until_success:.1f}% "
                          f"after {self.state.stage_updates} updates; next stage")
                finished = True
            if self.world > 1:
                finished = _agreed(finished)
            if finished:
                resize_rollout(model, full_steps)
                self.state.stage_done = True
                self.state.history.append({
                    "stage": s + 1, "scenario": str(scenario), "updates": self.state.stage_updates,
                    "env_steps": self.state.steps - start, "success_rate": success,
                })
            if self.rank:
                if finished:
                    break
                continue
            checkpoint = None
            if finished or self.state.updates % args.checkpoint_every == 0:
                checkpoint = self._checkpoint(model, scenario)
            if self.tracker is not None and args.gif_every and self.state.updates % args.gif_every == 0:
                self._log_gif(model, scenario)
            if self.on_update is not None:
                self.on_update(self._progress_report(model, s, success, checkpoint, finished))
            if finished:
                break
        if self.world > 1:
            from sb3_rgr.rgr_ppo.data_parallel import parameters_agree

            if not parameters_agree(model.policy):
                raise RuntimeError(f"the data-parallel ranks' weights differ at the end of {label}")
            model.gradient_reducer.close()
            model.gradient_reducer = None
        if self.rank == 0:
            stage_file = self._stage_path(s)
            stage_file.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(stage_file, model_archive(model, self._trainer_state(scenario)))
        env.close()

    @staticmethod
    def _rolling_success(model) -> float | None:
        buffer = model.ep_success_buffer
        return float(np.mean(buffer)) if buffer else None

    def _checkpoint(self, model, scenario: Scenario) -> Path:
        path = self.checkpoints.save(model, self._trainer_state(scenario))
        self.progress.report(f" | saved {path.name}")
        return path

    def _progress_report(self, model, stage: int, success: float | None, checkpoint: Path | None,
                         stage_finished: bool) -> dict[str, Any]:
        returns = [info["r"] for info in model.ep_info_buffer]
        return {
            "env_steps": self.state.steps, "updates": self.state.updates, "stage": stage + 1, "success": success,
            "return": float(np.mean(returns)) if returns else None, "checkpoint": checkpoint,
            "done": stage_finished and stage == len(self.stages) - 1,
        }

    def _log_gif(self, model, scenario: Scenario) -> None:
        args = self.args
        path = self.run_dir / runs.MEDIA / f"update{self.state.updates:07d}_{scenario}.gif"
        note = f"update {self.state.updates} · {self.state.steps:,} env steps"
        record_episode_gif(
            lambda: make_env(args.task, scenario, 1, args.seed + self.state.updates, args.max_cycles,
                             **side_kwargs(args), **env_options(args, self.state.stage)),
            [(METHOD_LABELS[args.method], model_policy(model))], path, note=note,
        )
        self.tracker.log_gif(path, self.state.steps, caption=f"{METHOD_LABELS[args.method]} {scenario}, {note}")

"""The SB3 logger of a run: TensorBoard events and ``progress.csv``, both indexed by environment steps.

SB3 counts ``num_timesteps`` in VecEnv rows, i.e. agent-steps, which changes meaning from one curriculum
stage (team size) to the next. The run's logs use environment steps (one step of one game) over the whole
run instead, so curves of different team sizes and stages share one axis. A resumed run drops what the
killed process logged after its checkpoint: TensorBoard through ``purge_step``, the CSV by rewriting it.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from stable_baselines3.common.logger import KVWriter, Logger, TensorBoardOutputFormat

CSV_COLUMNS = (
    "env_steps", "curriculum/stage", "curriculum/scenario", "time/updates",
    "rollout/success_rate", "rollout/ep_rew_mean", "rollout/ep_len_mean", "rollout/intrinsic_reward",
    "train/pred_loss", "train/loss", "train/value_loss", "train/entropy_loss", "time/env_steps_per_s",
    # PPO's health: how far each update moves the policy and how much of the return the value function explains.
    "train/policy_gradient_loss", "train/approx_kl", "train/clip_fraction", "train/explained_variance",
)
# Keys SB3 computes per ``learn()`` call; train.py calls ``learn`` once per update, so they would be wrong.
_PER_LEARN_KEYS = {"time/iterations", "time/time_elapsed", "time/total_timesteps"}


class _ResumableTensorBoard(TensorBoardOutputFormat):
    """SB3's TensorBoard writer with ``purge_step``: events of an earlier process at or after that step are
    hidden, so a resumed run shows each step once."""

    def __init__(self, folder: str, purge_step: int):
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=folder, purge_step=purge_step)
        self._is_closed = False


class ProgressCSV(KVWriter):
    """One row per update with the columns of :data:`CSV_COLUMNS` (empty where a value is absent); rows of an
    earlier process at or after ``resume_step`` are dropped first."""

    def __init__(self, path: str | os.PathLike, resume_step: int):
        self.path = Path(path)
        if self.path.exists():
            self._truncate(resume_step)
        new = not self.path.exists() or self.path.stat().st_size == 0
        self.file = open(self.path, "a", newline="")
        self.writer = csv.DictWriter(self.file, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        if new:
            self.writer.writeheader()
            self.file.flush()

    def _truncate(self, resume_step: int) -> None:
        with open(self.path, newline="") as fh:
            rows = [r for r in csv.DictReader(fh) if r.get("env_steps") and int(r["env_steps"]) < resume_step]
        tmp = self.path.with_name(f".{self.path.name}.tmp-{os.getpid()}")
        with open(tmp, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=CSV_COLUMNS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)
        os.replace(tmp, self.path)

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, tuple[str, ...]], step: int = 0) -> None:
        row = {k: v for k, v in key_values.items() if k in CSV_COLUMNS}
        row["env_steps"] = step
        self.writer.writerow(row)
        self.file.flush()

    def close(self) -> None:
        self.file.close()


class RunLogger(Logger):
    """SB3 ``Logger`` whose ``dump(step)`` maps SB3's agent-step counter to the run's environment steps.

    :param folder: the run's TensorBoard folder
    :param csv_path: the progress CSV
    :param resume_step: the first environment step this process logs: events of earlier processes at or after
        it are dropped (0 for a fresh run, the step after the checkpoint for a resumed one)
    """

    def __init__(self, folder: str | os.PathLike, csv_path: str | os.PathLike, resume_step: int = 0):
        Path(folder).mkdir(parents=True, exist_ok=True)
        formats: list[KVWriter] = [
            _ResumableTensorBoard(str(folder), resume_step), ProgressCSV(csv_path, resume_step)
        ]
        super().__init__(str(folder), formats)
        self.to_env_steps: Callable[[int], int] = lambda step: step

    def record(self, key: str, value: Any, exclude: str | tuple[str, ...] | None = None) -> None:
        if key in _PER_LEARN_KEYS:
            return
        super().record(key, value, exclude)

    def dump(self, step: int = 0) -> None:
        super().dump(self.to_env_steps(step))

    def close(self) -> None:
        for fmt in self.output_formats:
            fmt.close()


def read_progress_csv(path: str | os.PathLike) -> dict[str, list[float]]:
    """Columns of a progress CSV as float lists (``nan`` where empty)."""
    columns: dict[str, list[float]] = {}
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            for key, value in row.items():
                try:
                    columns.setdefault(key, []).append(float(value) if value not in ("", None) else math.nan)
                except ValueError:
                    columns.setdefault(key, []).append(math.nan)
    return columns

"""Checkpoints that survive being killed at any moment.

A checkpoint is an ordinary SB3 model archive (``RGRPPO.load`` reads it: policy, optimizer, step counters,
episode buffers) with one more member, ``rgr_trainer.json``:
the trainer's own state (curriculum stage, steps and updates done, W&B run id). It is written to a
temporary file in the same folder, flushed to disk and renamed over its final name with ``os.replace``, so
a reader sees either the complete old set of files or the complete new one. A non-finite parameter or
optimizer statistic is refused before anything is written.
"""

from __future__ import annotations

import io
import json
import os
import re
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .guards import NonFiniteError, non_finite_tensors

TRAINER_MEMBER = "rgr_trainer.json"
FORMAT_VERSION = 1
MODEL_MEMBERS = ("data", "policy.pth")
"""Members of every SB3 model archive of an on-policy algorithm."""
CHECKPOINT_MEMBERS = (*MODEL_MEMBERS, TRAINER_MEMBER)
_NAME = re.compile(r"ckpt_s(\d+)_(\d+)\.zip")


class CheckpointError(Exception):
    """A checkpoint that cannot be used; the message names the file and what is wrong with it."""

    def __init__(self, path: str | os.PathLike, reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"checkpoint {self.path} is unusable: {reason}")


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, payload: bytes) -> None:
    """Write ``payload`` to ``path`` through a temporary file and ``os.replace``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(payload)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    _fsync_dir(path.parent)


def model_archive(model, trainer_state: dict[str, Any]) -> bytes:
    """The bytes of ``model.save`` plus the trainer state.

    ``train.py`` normalises nothing outside the model, so the archive is everything needed to go on; any
    running statistics a model keeps as attributes travel in SB3's ``data`` member."""
    bad = non_finite_tensors(model.get_parameters())
    if bad:
        raise NonFiniteError(f"refusing to write a checkpoint: non-finite values in {', '.join(bad[:5])}")
    buffer = io.BytesIO()
    model.save(buffer)
    with zipfile.ZipFile(buffer, "a", compression=zipfile.ZIP_DEFLATED) as archive:
        state = {"format": FORMAT_VERSION, **trainer_state}
        archive.writestr(TRAINER_MEMBER, json.dumps(state, indent=2))
    return buffer.getvalue()


def check_archive(path: str | os.PathLike, required: Sequence[str] = MODEL_MEMBERS) -> None:
    """Check a model archive thoroughly (zip structure, every member's CRC, the ``required`` members); raise
    :class:`CheckpointError` naming the file otherwise.

    The zip check alone is not enough: a file cut in the middle of ``policy.pth`` (itself a zip) still opens,
    as that inner archive, so only the missing members tell that it was truncated."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "no such file")
    try:
        with zipfile.ZipFile(path) as archive:
            broken = archive.testzip()
            names = archive.namelist()
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError, ValueError) as exc:
        raise CheckpointError(path, f"{type(exc).__name__}: {exc} (truncated or corrupt)") from None
    if broken is not None:
        raise CheckpointError(path, f"member {broken!r} is corrupt (CRC mismatch)")
    missing = [m for m in required if m not in names]
    if missing:
        raise CheckpointError(path, f"missing {missing} (truncated, or not a model of this project)")


def read_trainer_state(path: str | os.PathLike) -> dict[str, Any]:
    """Check a checkpoint thoroughly (:func:`check_archive` with the trainer state) and return its trainer
    state; raise :class:`CheckpointError` naming the file otherwise."""
    path = Path(path)
    check_archive(path, CHECKPOINT_MEMBERS)
    try:
        with zipfile.ZipFile(path) as archive:
            state = json.loads(archive.read(TRAINER_MEMBER).decode())
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as exc:
        raise CheckpointError(path, f"{type(exc).__name__}: {exc} (truncated or corrupt)") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT_VERSION:
        raise CheckpointError(path, f"unknown trainer state format {state.get('format')!r}")
    return state


def read_model_info(path: str | os.PathLike) -> dict[str, Any]:
    """The SB3 ``data`` of a model archive (policy class, policy_kwargs, hyper-parameters), loaded on CPU, after
    :func:`check_archive`."""
    from stable_baselines3.common.save_util import load_from_zip_file

    check_archive(path)
    try:
        data, _, _ = load_from_zip_file(path, device="cpu", load_data=True, print_system_info=False)
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError, RuntimeError) as exc:
        raise CheckpointError(path, f"{type(exc).__name__}: {exc}") from None
    if data is None:
        raise CheckpointError(path, "no model data in the archive")
    return data


@dataclass(frozen=True)
class CheckpointInfo:
    path: Path
    stage: int
    steps: int


class CheckpointManager:
    """The checkpoints of one run, in ``folder``: ``ckpt_s{stage}_{env steps}.zip``, the newest ``keep``.

    :param folder: the run's checkpoint folder (created on first save)
    :param keep: number of checkpoints kept; older ones are deleted only after a newer one is on disk
    :param warn: where fallback messages go (the console)
    """

    def __init__(self, folder: str | os.PathLike, keep: int = 3, warn: Callable[[str], None] = print):
        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        self.folder = Path(folder)
        self.keep = keep
        self.warn = warn

    def list(self) -> list[CheckpointInfo]:
        """Checkpoints on disk, oldest first (by stage, then steps)."""
        if not self.folder.is_dir():
            return []
        found = []
        for entry in self.folder.iterdir():
            m = _NAME.fullmatch(entry.name)
            if m and entry.is_file():
                found.append(CheckpointInfo(entry, int(m.group(1)), int(m.group(2))))
        return sorted(found, key=lambda c: (c.stage, c.steps))

    def save(self, model, trainer_state: dict[str, Any]) -> Path:
        """Write a checkpoint atomically, then prune old ones; return its path."""
        payload = model_archive(model, trainer_state)
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / f"ckpt_s{int(trainer_state['stage']):02d}_{int(trainer_state['steps']):012d}.zip"
        atomic_write_bytes(path, payload)
        for old in self.list()[: -self.keep]:
            if old.path != path:
                old.path.unlink(missing_ok=True)
        return path

    def remove_stale_temporaries(self) -> None:
        """Delete the temporary files of writers that were killed mid-write (their process is gone)."""
        if not self.folder.is_dir():
            return
        for entry in self.folder.glob(".ckpt_*.tmp-*"):
            pid = entry.name.rsplit("-", 1)[-1]
            if pid.isdigit() and not Path(f"/proc/{pid}").exists():
                entry.unlink(missing_ok=True)

    def latest(self) -> tuple[Path, dict[str, Any]] | None:
        """The newest checkpoint that passes :func:`read_trainer_state`, falling back past broken ones
        (each one said through ``warn``). ``None`` when there is none at all; :class:`CheckpointError` when
        every checkpoint on disk is broken."""
        self.remove_stale_temporaries()
        candidates = self.list()
        errors: list[CheckpointError] = []
        for info in reversed(candidates):
            try:
                state = read_trainer_state(info.path)
            except CheckpointError as exc:
                errors.append(exc)
                self.warn(f"warning: {exc}; trying the previous checkpoint")
                continue
            if errors:
                self.warn(f"resuming from the older checkpoint {info.path}")
            return info.path, state
        if errors:
            names = ", ".join(str(e.path) for e in errors)
            raise CheckpointError(errors[0].path, f"no loadable checkpoint in {self.folder} (all broken: {names})")
        return None

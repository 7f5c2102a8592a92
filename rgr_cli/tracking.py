"""Weights & Biases tracking. ``wandb`` is imported here, inside functions, and only when a run tracks.

Without a login or without network the run goes offline by itself (``wandb sync`` uploads it later);
``WANDB_MODE`` set in the environment always wins. TensorBoard is mirrored with ``sync_tensorboard``, so
W&B shows exactly the curves of ``tb/``.
"""

from __future__ import annotations

import netrc
import os
import socket
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

ID_FILE = "wandb_id.txt"


def _api_host() -> str:
    return urlparse(os.environ.get("WANDB_BASE_URL", "https://api.wandb.ai")).hostname or "api.wandb.ai"


def has_login() -> bool:
    """An API key in the environment or in ``~/.netrc`` (where ``wandb login`` stores it)."""
    if os.environ.get("WANDB_API_KEY"):
        return True
    try:
        return netrc.netrc(os.environ.get("NETRC")).authenticators(_api_host()) is not None
    except (FileNotFoundError, netrc.NetrcParseError, OSError):
        return False


def reachable(host: str, timeout: float = 3.0) -> bool:
    try:
        with socket.create_connection((host, 443), timeout=timeout):
            return True
    except OSError:
        return False


def choose_mode() -> tuple[str, str]:
    """``(mode, why)``: the W&B mode this run uses and the reason, for the console."""
    forced = os.environ.get("WANDB_MODE")
    if forced:
        return forced, "WANDB_MODE is set"
    if not has_login():
        return "offline", "no W&B login (wandb login or WANDB_API_KEY); `wandb sync` uploads it later"
    host = _api_host()
    if not reachable(host):
        return "offline", f"{host} is unreachable; `wandb sync` uploads it later"
    return "online", "logged in"


class Tracker:
    """A W&B run mirroring the run's TensorBoard folder.

    Create it before the TensorBoard writer (``sync_tensorboard`` patches the writer class).

    :param run_dir: the run folder (W&B writes to ``run_dir/wandb``)
    :param name: run name
    :param config: the arguments of the run
    :param tags: tags (task, method, sizes, seed)
    :param project: W&B project
    :param entity: W&B entity
    :param resume: a resumed training run: continue the same W&B run when online
    :param group: W&B group (default: the run name, so a resumed offline run stays beside its first part)
    """

    def __init__(self, run_dir: Path, name: str, config: dict[str, Any], tags: list[str], project: str,
                 entity: str | None, resume: bool, group: str | None = None):
        import wandb

        self.wandb = wandb
        self.mode, self.why = choose_mode()
        id_path = run_dir / ID_FILE
        run_id = id_path.read_text().strip() if resume and id_path.exists() else None
        kwargs: dict[str, Any] = {}
        if run_id and self.mode == "online":
            kwargs.update(id=run_id, resume="allow")
        elif run_id:
            # W&B cannot resume an offline run: the resumed part becomes its own run in the same group.
            self.why += "; offline runs cannot be resumed, the resumed part is a new run in the same group"
        self.run = wandb.init(
            project=project, entity=entity, name=name, group=group or name, config=config, tags=tags,
            dir=str(run_dir), mode=self.mode, sync_tensorboard=True, save_code=False, **kwargs,
        )
        if self.run is not None and self.run.id and not run_id:
            id_path.write_text(self.run.id)

    def log_gif(self, path: Path, env_steps: int, caption: str | None = None) -> None:
        """Log a rendered episode (a GIF file) as ``media/episode`` with the environment step it was drawn at.

        Offline, W&B copies the file into the run folder and ``wandb sync`` uploads it with the rest.
        """
        video = self.wandb.Video(str(path), caption=caption, format="gif")
        self.run.log({"media/episode": video, "media/env_steps": env_steps})

    def log_cross_play(self, figure: Path, records: list[dict[str, Any]]) -> None:
        """Log a cross-play heat map (``media/cross_play``) and its cells as a table (``eval/cross_play``)."""
        columns = list(records[0]) if records else ["team", "opponent"]
        table = self.wandb.Table(columns=columns, data=[[r[c] for c in columns] for r in records])
        self.run.log({"media/cross_play": self.wandb.Image(str(figure)), "eval/cross_play": table})

    def finish(self, exit_code: int = 0) -> None:
        """Close the run and stop W&B's service process so nothing outlives the trainer."""
        try:
            self.run.finish(exit_code=exit_code)
        finally:
            self.wandb.teardown()

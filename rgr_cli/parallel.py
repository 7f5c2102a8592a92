"""The data-parallel processes of ``train.py --workers W``: rank 0 is the calling process, ranks 1 .. W-1 are
spawned here, and all of them meet in one gloo process group (a rendezvous file in a fresh temporary folder).

Started by ``torchrun`` (or any launcher that sets ``RANK``, ``WORLD_SIZE``, ``MASTER_ADDR`` and ``MASTER_PORT``),
every process is already a rank: they meet through ``env://`` instead, rank 0 tells the others the run's folder
and name (:func:`share_invocation`), and the ranks may sit on several machines, which then average their gradients
through gloo rather than through one machine's shared memory.

Every rank runs the same :class:`~rgr_cli.trainer.Trainer`; the ranks above 0 write nothing. A rank that fails takes
the others down with it: the survivors' next collective fails on the closed connection; a watchdog thread ends rank
0 when a spawned rank exits with an error (it may do so before joining the group, where rank 0 would wait for it),
and ends a spawned rank whose parent is gone; rank 0 stops the spawned processes whatever happens.
"""

from __future__ import annotations

import contextlib
import datetime
import multiprocessing
import os
import shutil
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from .config import TrainArgs, worker_count

TIMEOUT = datetime.timedelta(minutes=30)
"""How long a collective waits for a rank that neither answers nor closes its connection."""


def launched() -> tuple[int, int] | None:
    """``(rank, world size)`` of a process that a launcher such as ``torchrun`` started as one rank of a group, else
    ``None``."""
    if all(name in os.environ for name in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")):
        return int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    return None


def join_launched_group() -> None:
    """Join the launcher's group (``env://``, gloo: data-parallel training runs on the CPU)."""
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method="env://", timeout=TIMEOUT)


def share_invocation(invocation):
    """Rank 0's :class:`~rgr_cli.parsing.TrainInvocation` on every rank of the launched group: the run's folder and
    name (which hold the time of rank 0's start) and whether it resumes."""
    import torch.distributed as dist

    shared = [invocation]
    dist.broadcast_object_list(shared, src=0)
    return shared[0]


def _join_group(rank: int, world: int, rendezvous: str) -> None:
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{rendezvous}", rank=rank, world_size=world, timeout=TIMEOUT)


def _watch(failed: Callable[[], str | None]) -> threading.Event:
    """End this process (exit status 1) as soon as ``failed()`` returns a reason; checked twice a second until the
    returned event is set."""
    stop = threading.Event()

    def loop() -> None:
        while not stop.wait(0.5):
            reason = failed()
            if reason is not None:
                print(f"error: {reason}", file=sys.stderr, flush=True)
                os._exit(1)

    threading.Thread(target=loop, name="sb3-rgr-watchdog", daemon=True).start()
    return stop


def _worker(args: TrainArgs, run_dir: Path, name: str, resume_from: tuple[Path, dict[str, Any]] | None, rank: int,
            rendezvous: str) -> None:
    import torch as th
    import torch.distributed as dist

    from .trainer import Trainer

    parent = os.getppid()
    _watch(lambda: "rank 0 is gone" if os.getppid() != parent else None)
    if args.torch_threads:
        th.set_num_threads(args.torch_threads)
    _join_group(rank, args.workers, rendezvous)
    try:
        Trainer(args, run_dir, name, resume_from, rank=rank).run()
    finally:
        dist.destroy_process_group()


@contextlib.contextmanager
def data_parallel(args: TrainArgs, run_dir: Path, name: str, resume_from: tuple[Path, dict[str, Any]] | None,
                  target: Callable[..., None] | None = None) -> Iterator[None]:
    """Within the block this process is rank 0 of ``args.workers`` ranks (nothing happens for one worker).

    :param target: what the spawned ranks run, called as ``target(args, run_dir, name, resume_from, rank,
        rendezvous)`` (default: the rank's share of the training)
    """
    if worker_count(args) == 1:
        yield
        return
    import torch.distributed as dist

    if launched() is not None:  # every rank runs already, in a group it joined (join_launched_group)
        try:
            yield
        finally:
            dist.destroy_process_group()
        return

    folder = Path(tempfile.mkdtemp(prefix="sb3_rgr_rendezvous_"))
    rendezvous = str(folder / "group")
    context = multiprocessing.get_context("spawn")
    workers = [
        context.Process(target=target or _worker, args=(args, run_dir, name, resume_from, rank, rendezvous),
                        daemon=True, name=f"sb3-rgr-rank{rank}")
        for rank in range(1, args.workers)
    ]
    try:
        for worker in workers:
            worker.start()

        def failed() -> str | None:
            for worker in workers:
                if worker.exitcode:  # None while it runs, 0 once it finished
                    return f"data-parallel {worker.name} exited with status {worker.exitcode}"
            return None

        watchdog = _watch(failed)
        _join_group(0, args.workers, rendezvous)
        try:
            yield
        finally:
            # From here a rank that ends (or is ended below) is no news: rank 0 reports its own outcome.
            watchdog.set()
            dist.destroy_process_group()
        for worker in workers:
            worker.join(timeout=60)
    finally:
        for worker in workers:
            if worker.is_alive():
                worker.terminate()
                worker.join()
        shutil.rmtree(folder, ignore_errors=True)

"""Data-parallel PPO over ``torch.distributed`` ranks: every rank collects its own games and trains on its own half
(third, ...) of every minibatch; the gradients are averaged between the backward pass and the clipping.

Each rank holds a full model and an env of its own games. The ranks start from rank 0's parameters
(:func:`broadcast_parameters`) and then stay identical without further copies: they take the same number of
minibatches per update, the all-reduce leaves the same averaged gradient on every rank (gloo reduces each chunk
once and hands every rank the same bits), and the same clipping and optimizer step follow. A global minibatch is
the union of one local minibatch per rank (stratified over the ranks' games); advantages are normalised per local
minibatch, and SB3's episode statistics of a rank see its own games only.

    dist.init_process_group("gloo", init_method=..., rank=rank, world_size=world)
    model = RGRPPO(policy, env_of_this_rank, batch_size=local_rows, ...)
    broadcast_parameters(model.policy)
    model.gradient_reducer = GradientAverager(model.policy)
    model.learn(...)
"""

from __future__ import annotations

import os
import platform
import uuid
from multiprocessing import shared_memory

import numpy as np
import torch as th
import torch.distributed as dist
from torch import nn


class GradientAverager:
    """Averages the gradients of ``module``'s parameters over the ranks of ``group`` in one flat all-reduce.

    Called by :meth:`~sb3_rgr.RGRPPO.train` after every ``loss.backward()`` (``model.gradient_reducer``). A parameter
    that got no gradient on this rank counts as a zero gradient, so the ranks always reduce the same layout.

    :param module: the policy (its parameters, in ``parameters()`` order, are the layout)
    :param group: the process group (``None``: the default one)
    """

    def __init__(self, module: nn.Module, group: dist.ProcessGroup | None = None):
        self.params = [p for p in module.parameters() if p.requires_grad]
        self.group = group
        self.world = dist.get_world_size(group)
        # gloo and the shared block are CPU-side (data-parallel training runs on the CPU)
        self.flat = th.zeros(sum(p.numel() for p in self.params), dtype=th.float32, device="cpu")

    def _gather(self, flat: th.Tensor) -> None:
        offset = 0
        for p in self.params:
            n = p.numel()
            if p.grad is None:
                flat[offset : offset + n].zero_()
            else:
                flat[offset : offset + n].copy_(p.grad.reshape(-1))
            offset += n

    def _scatter(self, flat: th.Tensor) -> None:
        offset = 0
        for p in self.params:
            n = p.numel()
            chunk = flat[offset : offset + n].view_as(p)
            if p.grad is None:
                p.grad = chunk.clone()
            else:
                p.grad.copy_(chunk)
            offset += n

    def __call__(self) -> None:
        self._gather(self.flat)
        dist.all_reduce(self.flat, op=dist.ReduceOp.SUM, group=self.group)
        self.flat.div_(self.world)
        self._scatter(self.flat)

    def close(self) -> None:
        """Release what the averager holds (nothing for gloo)."""


class SharedMemoryUnavailable(RuntimeError):
    """Raised on every rank alike when rank 0 cannot create the block (:func:`gradient_averager` then uses gloo)."""


class SharedMemoryAverager(GradientAverager):
    """The same average for ranks on one x86-64 machine, through one shared-memory block instead of gloo.

    gloo's all-reduce of a small policy's gradients (~73k floats) costs ~2 ms and makes the ranks wait on each other
    at every minibatch; here every rank writes its gradient to its own row of the block, raises its flag, spins
    (yielding the core) until every rank's flag is up, and sums the rows in rank order, so every rank gets the same
    bits. A second flag per call says a rank has read the block; the next write waits for it. x86-64 keeps stores
    in order, which is what makes a raised flag imply the row is written; elsewhere use :class:`GradientAverager`.
    The group (gloo) is used once, to share the block's name.

    :param module: the policy
    :param group: the process group of the ranks, all on this machine
    """

    def __init__(self, module: nn.Module, group: dist.ProcessGroup | None = None):
        super().__init__(module, group)
        self.rank = dist.get_rank(group)
        n = len(self.flat)
        name: list[str | None] = [None]
        size = self.world * n * 4 + self.world * 8
        if self.rank == 0:
            try:
                self.memory = shared_memory.SharedMemory(name=f"sb3rgr_{os.getpid()}_{uuid.uuid4().hex[:12]}",
                                                         create=True, size=size)
                name[0] = self.memory.name
            except OSError:  # no /dev/shm, or it is full: every rank hears it below
                pass
        dist.broadcast_object_list(name, src=0, group=group)
        if name[0] is None:
            raise SharedMemoryUnavailable("rank 0 could not create the shared-memory block")
        if self.rank != 0:
            self.memory = shared_memory.SharedMemory(name=name[0])
            if "LOCAL_WORLD_SIZE" in os.environ:
                # A launcher's process has a resource tracker of its own, which would take the block, rank 0's to
                # unlink, for a leak at exit; spawned ranks share rank 0's tracker.
                from multiprocessing import resource_tracker

                resource_tracker.unregister(self.memory._name, "shared_memory")
        self.rows = th.from_numpy(np.ndarray((self.world, n), dtype=np.float32, buffer=self.memory.buf))
        self.flags = np.ndarray((self.world,), dtype=np.int64, buffer=self.memory.buf, offset=self.world * n * 4)
        self.flags[self.rank] = 0
        self.calls = 0
        dist.barrier(group=group)
        if self.rank == 0:
            self.memory.unlink()  # the name goes; the mapping lives until every rank closes it

    def _wait(self, target: int) -> None:
        while (self.flags < target).any():
            os.sched_yield()

    def __call__(self) -> None:
        k = self.calls
        self.calls += 1
        self._wait(2 * k)  # every rank has read the previous call's rows
        self._gather(self.rows[self.rank])
        self.flags[self.rank] = 2 * k + 1
        self._wait(2 * k + 1)
        self.flat.copy_(self.rows[0])
        for r in range(1, self.world):
            self.flat.add_(self.rows[r])
        self.flags[self.rank] = 2 * k + 2
        self.flat.div_(self.world)
        self._scatter(self.flat)

    def close(self) -> None:
        self.rows = self.flags = None
        self.memory.close()


def gradient_averager(module: nn.Module, group: dist.ProcessGroup | None = None) -> GradientAverager:
    """The fastest averager for the group: shared memory on x86-64 with every rank on this machine (a launcher such
    as torchrun says so in ``LOCAL_WORLD_SIZE``), else gloo."""
    local = os.environ.get("LOCAL_WORLD_SIZE")
    one_machine = local is None or int(local) == dist.get_world_size(group)
    if one_machine and platform.machine().lower() in ("x86_64", "amd64"):
        try:
            return SharedMemoryAverager(module, group)
        except SharedMemoryUnavailable:
            pass
    return GradientAverager(module, group)


def broadcast_parameters(module: nn.Module, src: int = 0, group: dist.ProcessGroup | None = None) -> None:
    """Copy rank ``src``'s parameters and buffers of ``module`` to every rank (in place)."""
    with th.no_grad():
        for tensor in [*module.parameters(), *module.buffers()]:
            dist.broadcast(tensor.data, src=src, group=group)


def parameters_agree(module: nn.Module, group: dist.ProcessGroup | None = None) -> bool:
    """Whether every rank holds bitwise the same parameters (their elementwise minimum and maximum over the ranks
    are equal)."""
    with th.no_grad():
        low = th.cat([p.detach().reshape(-1) for p in module.parameters()]).cpu()
        high = low.clone()
        dist.all_reduce(low, op=dist.ReduceOp.MIN, group=group)
        dist.all_reduce(high, op=dist.ReduceOp.MAX, group=group)
        return bool(th.equal(low, high))

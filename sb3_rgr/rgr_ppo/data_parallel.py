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
        self.flat = th.zeros(sum(p.numel() for p in self.params), dtype=th.float32)

    def __call__(self) -> None:
        offset = 0
        for p in self.params:
            n = p.numel()
            if p.grad is None:
                self.flat[offset : offset + n].zero_()
            else:
                self.flat[offset : offset + n].copy_(p.grad.reshape(-1))
            offset += n
        dist.all_reduce(self.flat, op=dist.ReduceOp.SUM, group=self.group)
        self.flat.div_(self.world)
        offset = 0
        for p in self.params:
            n = p.numel()
            chunk = self.flat[offset : offset + n].view_as(p)
            if p.grad is None:
                p.grad = chunk.clone()
            else:
                p.grad.copy_(chunk)
            offset += n


def broadcast_parameters(module: nn.Module, src: int = 0, group: dist.ProcessGroup | None = None) -> None:
    """Copy rank ``src``'s parameters and buffers of ``module`` to every rank (in place)."""
    with th.no_grad():
        for tensor in [*module.parameters(), *module.buffers()]:
            dist.broadcast(tensor.data, src=src, group=group)


def parameters_agree(module: nn.Module, group: dist.ProcessGroup | None = None) -> bool:
    """Whether every rank holds bitwise the same parameters (a checksum compared over the ranks)."""
    with th.no_grad():
        flat = th.cat([p.detach().reshape(-1).double() for p in module.parameters()])
        mine = th.stack([flat.sum(), (flat * th.arange(1, len(flat) + 1, dtype=th.float64)).sum()])
        low, high = mine.clone(), mine.clone()
        dist.all_reduce(low, op=dist.ReduceOp.MIN, group=group)
        dist.all_reduce(high, op=dist.ReduceOp.MAX, group=group)
        return bool(th.equal(low, high))

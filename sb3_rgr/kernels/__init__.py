"""Fused CPU kernels, compiled on first use with PyTorch's C++ extension tool and cached.

The team attention of :class:`~sb3_rgr.modules.TeamCommunication` works on teams of a few agents; PyTorch
runs each hop as some 25 small kernels (batched 5 x 32 products, a written-out softmax, their backward),
whose fixed costs dominate a CPU update. ``team_attention.cpp`` does one hop in one loop over the teams,
forward and backward.

The build needs a C++ compiler (the first call takes about 30 s; later processes load the cached build from
``TORCH_EXTENSIONS_DIR``, by default ``~/.cache/torch_extensions``). Without one, or with
``SB3_RGR_KERNELS=0`` in the environment, everything runs on plain PyTorch operations, with a warning when
the build failed.
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import warnings
from types import ModuleType

import torch as th
from torch.autograd.function import once_differentiable

_SOURCE = pathlib.Path(__file__).with_name("team_attention.cpp")
_NO_MASK = th.empty(0, dtype=th.bool)
_state: dict[str, ModuleType | None] = {}


def _cpu_tag() -> str:
    """A short hash of this CPU's feature flags: the build uses ``-march=native``, so a cache directory
    shared by different machines must not hand one machine's binary to another."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith("flags")), "")
    except OSError:
        flags = ""
    return hashlib.sha1(flags.encode()).hexdigest()[:8]


def enabled() -> bool:
    """Whether the fused kernels may be used (``SB3_RGR_KERNELS=0`` turns them off)."""
    return os.environ.get("SB3_RGR_KERNELS", "1") != "0"


def team_attention_ops() -> ModuleType | None:
    """The compiled extension, or ``None`` when it is disabled or cannot be built (warned once)."""
    if not enabled():
        return None
    if "team_attention" not in _state:
        try:
            from torch.utils.cpp_extension import load_inline

            _state["team_attention"] = load_inline(
                name=f"sb3_rgr_team_attention_{_cpu_tag()}",
                cpp_sources=_SOURCE.read_text(),
                functions=["team_attention_forward", "team_attention_backward"],
                extra_cflags=["-O3", "-march=native", "-fopenmp-simd"],
                verbose=False,
            )
        except Exception as error:  # noqa: BLE001 - any build failure falls back to PyTorch operations
            warnings.warn(
                f"sb3_rgr: the fused team-attention kernel could not be built ({type(error).__name__}: {error}); "
                "using plain PyTorch operations, which are slower on CPU.",
                RuntimeWarning,
                stacklevel=2,
            )
            _state["team_attention"] = None
    return _state["team_attention"]


class TeamAttentionHop(th.autograd.Function):
    """One hop ``ReLU(softmax_masked(q k^T * scale) v)`` per team with the fused kernel (first derivatives only).

    :param qkv: ``(B, N, 3 d)``, ``q``, ``k``, ``v`` side by side
    :param mask: ``(B, N, N)`` bool, or ``None`` when every teammate is heard
    :param scale: the logits' factor, ``1 / sqrt(d)``
    :return: ``(B, N, d)``
    """

    @staticmethod
    def forward(ctx, qkv: th.Tensor, mask: th.Tensor | None, scale: float) -> th.Tensor:
        ops = team_attention_ops()
        assert ops is not None, "TeamAttentionHop needs the compiled kernel"
        qkv = qkv.contiguous()
        out, weights = ops.team_attention_forward(qkv, _NO_MASK if mask is None else mask, scale)
        ctx.save_for_backward(qkv, weights, out)
        ctx.scale = scale
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: th.Tensor):
        qkv, weights, out = ctx.saved_tensors
        grad_qkv = team_attention_ops().team_attention_backward(grad_out, qkv, weights, out, ctx.scale)
        return grad_qkv, None, None

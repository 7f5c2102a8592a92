"""Fused CPU kernels, compiled on first use with PyTorch's C++ extension tool and cached.

Two attentions of the extractor work on a handful of entities per row: the team attention of
:class:`~sb3_rgr.modules.TeamCommunication` (teams of a few agents) and the GAT attention of
:class:`~sb3_rgr.modules.OpponentGraphReasoning` (``M`` targets over ``N + M`` sources). PyTorch runs each
as some 20-25 small kernels (batched products of tiny matrices, a written-out softmax, their backward)
whose fixed costs dominate a CPU update; ``team_attention.cpp`` and ``pair_attention.cpp`` do each in one
loop over the rows, forward and backward (``bench/profile_update.py`` beside
``SB3_RGR_KERNELS=0 python bench/profile_update.py`` shows what they save on an iteration).

The build needs a C++ compiler (the first call takes about 30 s; later processes load the cached build from
``TORCH_EXTENSIONS_DIR``, by default ``~/.cache/torch_extensions``, one folder per CPU, source text and
checkout). Without one, or with ``SB3_RGR_KERNELS=0`` in the environment, everything runs on plain PyTorch
operations, with a warning when the build failed.
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import warnings
from types import ModuleType

import torch as th
from torch.autograd.function import once_differentiable

_SOURCES = ("team_attention.cpp", "pair_attention.cpp")
_HEADERS = ("softmax_rows.h",)
_FUNCTIONS = ["team_attention_forward", "team_attention_backward", "pair_attention_forward", "pair_attention_backward"]
_NO_MASK = th.empty(0, dtype=th.bool)
_state: dict[str, ModuleType | None] = {}


def _build_tag(here: pathlib.Path | None = None) -> str:
    """A short hash of this CPU's feature flags, the kernels' source text and this checkout's path: the build
    uses ``-march=native``, so a cache directory shared by different machines must not hand one machine's binary
    to another; and PyTorch rebuilds whenever the build script changes, so two checkouts (clones, worktrees)
    sharing one directory would rebuild on every switch between them and could load a half-written binary."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith("flags")), "")
    except OSError:
        flags = ""
    here = here or pathlib.Path(__file__).parent
    digest = hashlib.sha1(flags.encode())
    for name in (*_SOURCES, *_HEADERS):
        digest.update((here / name).read_bytes())
    digest.update(str(here.resolve()).encode())
    return digest.hexdigest()[:10]


def enabled() -> bool:
    """Whether the fused kernels may be used (``SB3_RGR_KERNELS=0`` turns them off)."""
    return os.environ.get("SB3_RGR_KERNELS", "1") != "0"


def ops() -> ModuleType | None:
    """The compiled extension, or ``None`` when it is disabled or cannot be built (warned once)."""
    if not enabled():
        return None
    if "ops" not in _state:
        try:
            from torch.utils.cpp_extension import load_inline

            here = pathlib.Path(__file__).parent
            _state["ops"] = load_inline(
                name=f"sb3_rgr_kernels_{_build_tag()}",
                cpp_sources=[(here / name).read_text() for name in _SOURCES],
                functions=_FUNCTIONS,
                extra_cflags=["-O3", "-march=native", "-fopenmp-simd"],
                extra_include_paths=[str(here)],
                verbose=False,
            )
        except Exception as error:  # noqa: BLE001 - any build failure falls back to PyTorch operations
            warnings.warn(
                f"sb3_rgr: the fused CPU kernels could not be built ({type(error).__name__}: {error}); "
                "using plain PyTorch operations, which are slower on CPU.",
                RuntimeWarning,
                stacklevel=2,
            )
            _state["ops"] = None
    return _state["ops"]


def usable(x: th.Tensor) -> bool:
    """Whether the fused kernels can take ``x``: a CPU float32 / float64 tensor, a built extension, and no graph
    being traced (an exported graph holds the general path)."""
    return (x.device.type == "cpu" and x.dtype in (th.float32, th.float64) and not th.jit.is_tracing()
            and ops() is not None)


class TeamAttentionHop(th.autograd.Function):
    """One hop ``ReLU(softmax_masked(q k^T * scale) v)`` per team with the fused kernel (first derivatives only).

    :param qkv: ``(B, N, 3 d)``, ``q``, ``k``, ``v`` side by side
    :param mask: ``(B, N, N)`` bool, or ``None`` when every teammate is heard
    :param scale: the logits' factor, ``1 / sqrt(d)``
    :return: ``(B, N, d)``
    """

    @staticmethod
    def forward(ctx, qkv: th.Tensor, mask: th.Tensor | None, scale: float) -> th.Tensor:
        qkv = qkv.contiguous()
        out, weights = ops().team_attention_forward(qkv, _NO_MASK if mask is None else mask, scale)
        ctx.save_for_backward(qkv, weights, out)
        ctx.scale = scale
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: th.Tensor):
        qkv, weights, out = ctx.saved_tensors
        grad_qkv = ops().team_attention_backward(grad_out, qkv, weights, out, ctx.scale)
        return grad_qkv, None, None


class PairAttention(th.autograd.Function):
    """GAT attention of the last ``T`` sources (targets) over all ``S`` sources, fused (first derivatives only):
    ``out_j = sum_k softmax_k(LeakyReLU(a_t . z_j + a_s . z_k)) z_k`` over the present sources.

    :param z: ``(R, S, d)`` sources
    :param pair: ``(2, d)``, rows ``a_t`` and ``a_s``
    :param mask: ``(R, S)`` bool of present sources, or ``None`` when all are
    :param n_targets: ``T``
    :param negative_slope: of the LeakyReLU
    :return: ``(R, T, d)``
    """

    @staticmethod
    def forward(ctx, z, pair, mask, n_targets, negative_slope):
        z, pair = z.contiguous(), pair.contiguous()
        out, weights, scores = ops().pair_attention_forward(
            z, pair, _NO_MASK if mask is None else mask, n_targets, negative_slope
        )
        ctx.save_for_backward(z, pair, weights, scores)
        ctx.negative_slope = negative_slope
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        z, pair, weights, scores = ctx.saved_tensors
        grad_z, grad_pair = ops().pair_attention_backward(grad_out, z, pair, weights, scores, ctx.negative_slope)
        return grad_z, grad_pair, None, None, None

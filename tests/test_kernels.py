"""The fused team-attention kernel against the plain PyTorch path it replaces."""

from __future__ import annotations

import math

import pytest
import torch as th

from sb3_rgr import kernels
from sb3_rgr.modules import TeamCommunication, masked_softmax

th.set_num_threads(1)


def neighbours(batch: int, n: int, p: float, generator: th.Generator) -> th.Tensor:
    return (th.rand(batch, n, n, generator=generator) < p) | th.eye(n, dtype=th.bool)


def both_paths(module: TeamCommunication, m: th.Tensor, mask: th.Tensor, monkeypatch) -> list[tuple[th.Tensor, ...]]:
    """(output, grad of m, grad of W_QKV) with the kernel, then with PyTorch operations."""
    results = []
    for use_kernel in (True, False):
        with monkeypatch.context() as patch:
            if not use_kernel:
                patch.setattr(kernels, "team_attention_ops", lambda: None)
            x = m.detach().clone().requires_grad_()
            out = module(x, mask)
            grad_m, grad_w = th.autograd.grad(out, [x, module.qkv.weight], th.ones_like(out) + out.detach())
            results.append((out.detach(), grad_m, grad_w))
    return results


def test_the_kernel_builds_on_this_machine():
    assert kernels.enabled()
    assert kernels.team_attention_ops() is not None, "a C++ compiler is needed for the fused kernel"


@pytest.mark.parametrize("p", [1.0, 0.5, 0.0])
@pytest.mark.parametrize("dtype,tol", [(th.float64, 1e-12), (th.float32, 1e-5)])
def test_team_communication_is_the_same_with_and_without_the_kernel(p, dtype, tol, monkeypatch):
    generator = th.Generator().manual_seed(0)
    module = TeamCommunication(8, n_hops=3).to(dtype)
    m = th.randn(13, 5, 8, generator=generator, dtype=dtype)
    fused, plain = both_paths(module, m, neighbours(13, 5, p, generator), monkeypatch)
    for a, b in zip(fused, plain, strict=True):
        assert th.allclose(a, b, atol=tol, rtol=tol)


def test_kernel_gradients_match_finite_differences():
    generator = th.Generator().manual_seed(1)
    qkv = th.randn(6, 4, 3 * 5, generator=generator, dtype=th.float64, requires_grad=True)
    for mask in (None, neighbours(6, 4, 0.5, generator)):
        assert th.autograd.gradcheck(lambda x, mask=mask: kernels.TeamAttentionHop.apply(x, mask, 0.4), (qkv,))


def test_a_row_that_hears_nobody_gets_zero():
    generator = th.Generator().manual_seed(2)
    qkv = th.randn(3, 4, 3 * 6, generator=generator, dtype=th.float64)
    mask = neighbours(3, 4, 0.5, generator)
    mask[1, 2] = False
    q, k, v = qkv.chunk(3, dim=-1)
    expected = th.relu(masked_softmax((q @ k.transpose(1, 2)) / math.sqrt(6), mask) @ v)
    got = kernels.TeamAttentionHop.apply(qkv, mask, 1 / math.sqrt(6))
    assert th.allclose(got, expected, atol=1e-12) and th.all(got[1, 2] == 0)


def test_the_environment_switch_turns_the_kernel_off(monkeypatch):
    monkeypatch.setenv("SB3_RGR_KERNELS", "0")
    assert not kernels.enabled() and kernels.team_attention_ops() is None

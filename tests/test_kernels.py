"""The fused CPU kernels against the plain PyTorch paths they replace."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import pytest
import torch as th
from torch.nn import functional as F

from sb3_rgr import kernels
from sb3_rgr.modules import OpponentGraphReasoning, TeamCommunication, masked_softmax

th.set_num_threads(1)


def neighbours(batch: int, n: int, p: float, generator: th.Generator) -> th.Tensor:
    return (th.rand(batch, n, n, generator=generator) < p) | th.eye(n, dtype=th.bool)


def both_paths(module: th.nn.Module, call, inputs: list[th.Tensor], monkeypatch) -> list[tuple[th.Tensor, ...]]:
    """(output, grads of the inputs and of every parameter of ``module``) of ``call(*inputs)`` with the kernels,
    then with PyTorch operations."""
    results = []
    for use_kernel in (True, False):
        with monkeypatch.context() as patch:
            if not use_kernel:
                patch.setattr(kernels, "ops", lambda: None)
            xs = [x.detach().clone().requires_grad_() for x in inputs]
            out = call(*xs)
            grads = th.autograd.grad(out, xs + list(module.parameters()), th.ones_like(out) + out.detach())
            results.append((out.detach(), *grads))
    return results


def test_the_kernel_builds_on_this_machine():
    assert kernels.enabled()
    assert kernels.ops() is not None, "a C++ compiler is needed for the fused kernels"


@pytest.mark.parametrize("p", [1.0, 0.5, 0.0])
@pytest.mark.parametrize("dtype,tol", [(th.float64, 1e-12), (th.float32, 1e-5)])
def test_team_communication_is_the_same_with_and_without_the_kernel(p, dtype, tol, monkeypatch):
    generator = th.Generator().manual_seed(0)
    module = TeamCommunication(8, n_hops=3).to(dtype)
    m = th.randn(13, 5, 8, generator=generator, dtype=dtype)
    mask = neighbours(13, 5, p, generator)
    fused, plain = both_paths(module, lambda x: module(x, mask), [m], monkeypatch)
    for a, b in zip(fused, plain, strict=True):
        assert th.allclose(a, b, atol=tol, rtol=tol)


@pytest.mark.parametrize("alive", [1.0, 0.6, 0.0])
@pytest.mark.parametrize("dtype,tol", [(th.float64, 1e-12), (th.float32, 1e-5)])
def test_relation_graph_is_the_same_with_and_without_the_kernel(alive, dtype, tol, monkeypatch):
    generator = th.Generator().manual_seed(3)
    module = OpponentGraphReasoning(4, 8).to(dtype)
    with th.no_grad():
        module.pair_score.weight.normal_(generator=generator)  # large enough scores for both LeakyReLU sides
    rows, n, m = 17, 4, 3
    agents = th.randn(rows, n, 4, generator=generator, dtype=dtype)
    opponents = th.randn(rows, m, 4, generator=generator, dtype=dtype)
    agents_mask = (th.rand(rows, n, generator=generator) < 0.7).to(dtype)
    agents_mask[:, 0] = 1.0
    opponents_mask = (th.rand(rows, m, generator=generator) < alive).to(dtype)
    fused, plain = both_paths(
        module, lambda a, o: module(a, agents_mask, o, opponents_mask), [agents, opponents], monkeypatch
    )
    for x, y in zip(fused, plain, strict=True):
        assert th.allclose(x, y, atol=tol, rtol=tol)


def test_pair_attention_gradients_match_finite_differences():
    generator = th.Generator().manual_seed(4)
    z = th.randn(5, 6, 3, generator=generator, dtype=th.float64, requires_grad=True)
    pair = th.randn(2, 3, generator=generator, dtype=th.float64, requires_grad=True)
    present = th.rand(5, 6, generator=generator) < 0.6
    present[2] = False
    for mask in (None, present):
        assert th.autograd.gradcheck(
            lambda z, pair, mask=mask: kernels.PairAttention.apply(z, pair, mask, 2, 0.2), (z, pair)
        )


def test_pair_attention_is_the_written_out_gat_attention():
    generator = th.Generator().manual_seed(5)
    z = th.randn(4, 5, 3, generator=generator, dtype=th.float64)
    pair = th.randn(2, 3, generator=generator, dtype=th.float64)
    present = th.rand(4, 5, generator=generator) < 0.6
    present[1] = False
    terms = z @ pair.t()
    scores = F.leaky_relu(terms[:, -2:, :1] + terms[:, None, :, 1], 0.2)
    expected = masked_softmax(scores, present[:, None, :]) @ z
    got = kernels.PairAttention.apply(z, pair, present, 2, 0.2)
    assert th.allclose(got, expected, atol=1e-12) and th.all(got[1] == 0)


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
    assert not kernels.enabled() and kernels.ops() is None


def test_each_checkout_and_source_text_gets_its_own_build_folder(tmp_path):
    # One shared folder made two checkouts rebuild on every switch between them (and race on the binary).
    package = Path(kernels.__file__).parent
    copies = []
    for name in ("a", "b"):
        folder = tmp_path / name
        folder.mkdir()
        for source in (*kernels._SOURCES, *kernels._HEADERS):
            shutil.copy(package / source, folder / source)
        copies.append(folder)
    tags = [kernels._build_tag(folder) for folder in copies]
    assert kernels._build_tag(copies[0]) == tags[0] and len({*tags, kernels._build_tag()}) == 3
    (copies[1] / kernels._HEADERS[0]).write_text((copies[1] / kernels._HEADERS[0]).read_text() + "\n// edited\n")
    assert kernels._build_tag(copies[1]) != tags[1]

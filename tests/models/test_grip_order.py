"""The first graph convolution aggregates before it convolves: the same function, and the same gradients."""

from __future__ import annotations

import pytest
import torch

from satp.contracts.graph import fixed_graph
from satp.models.grip import ConvTemporalGraphical


def _inputs(dtype, B=3, c=4, T=6, V=20, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, c, T, V, generator=g, dtype=dtype)
    pos = torch.rand(B, V, 2, generator=g) * 30
    present = torch.rand(B, V, generator=g) < 0.6
    A = fixed_graph(pos, present, 10.0, 2).to(dtype) + torch.rand(3, V, V, generator=g, dtype=dtype)
    return x, A


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 1e-5)])
def test_aggregate_first_equals_conv_first(dtype, tol):
    torch.manual_seed(0)
    gcn = ConvTemporalGraphical(4, 64, 3).to(dtype)
    x, A = _inputs(dtype)
    x.requires_grad_()
    A.requires_grad_()
    outs, grads = [], []
    for f in (gcn.conv_first, gcn.aggregate_first):
        y = f(x, A)
        (g,) = torch.autograd.grad((y * torch.linspace(-1, 1, y.numel(), dtype=dtype).view_as(y)).sum(),
                                   [gcn.conv.weight], retain_graph=True)
        gx, gA, gb = torch.autograd.grad(y.square().sum(), [x, A, gcn.conv.bias])
        outs.append(y.detach())
        grads.append((g, gx, gA, gb))
    assert outs[0].shape == (3, 64, 6, 20)
    scale = outs[0].abs().max()
    assert float((outs[0] - outs[1]).abs().max() / scale) < tol
    for a, b in zip(*grads):
        assert float((a - b).abs().max() / a.abs().max()) < tol


def test_forward_picks_the_cheaper_order():
    first, later = ConvTemporalGraphical(4, 64, 3), ConvTemporalGraphical(64, 64, 3)
    x4, A = _inputs(torch.float32)
    x64 = torch.randn(3, 64, 6, 20)
    assert torch.equal(first(x4, A), first.aggregate_first(x4, A))
    assert torch.equal(later(x64, A), later.conv_first(x64, A))

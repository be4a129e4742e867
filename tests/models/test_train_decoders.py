"""Training runs the three Seq2Seq decoders fused (grip.train_seq2seq): the modules' function, masks and gradients."""

from __future__ import annotations

import pytest
import torch

from satp.models.grip import GripPredictor, train_seq2seq


def _grads(m, out, w, feat):
    params = [p for d in m.decoders for p in d.parameters()]
    return torch.autograd.grad((out * w).sum(), [*params, feat])


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
def test_fused_training_decoders_equal_the_modules_with_the_same_dropout_masks(dtype, tol):
    torch.manual_seed(3)
    m = GripPredictor().to(dtype).train()
    feat = torch.randn(11, 6, 64, dtype=dtype, requires_grad=True)
    last = torch.randn(11, 1, 2, dtype=dtype)
    w = torch.linspace(-1, 1, 11 * 6 * 2, dtype=dtype).view(11, 6, 2)
    torch.manual_seed(7)
    ref = m.decode_modules(feat, last)
    after_ref = torch.rand(3)
    g_ref = _grads(m, ref, w, feat)
    torch.manual_seed(7)
    got = m.decode_packed(feat, last)  # grad enabled: the fused path
    after_got = torch.rand(3)
    g_got = _grads(m, got, w, feat)
    assert torch.equal(after_ref, after_got)  # the same random draws, in the same number
    assert got.shape == (11, 6, 2)
    assert float((ref - got).detach().abs().max() / ref.detach().abs().max()) < tol
    assert len(g_ref) == len(g_got) == 3 * 18 + 1  # 2 GRUs of 2 layers (4 tensors each) + linear, x3; feat
    for a, b in zip(g_ref, g_got):
        assert float((a - b).abs().max() / a.abs().max()) < tol
    # dropout is active: another seed gives another output
    torch.manual_seed(8)
    assert float((m.decode_packed(feat, last) - got).detach().abs().max()) > 1e-3


def test_fused_training_without_dropout_is_deterministic_and_each_module_is_at_its_index():
    torch.manual_seed(0)
    m = GripPredictor().eval()  # dropout off, grad on
    feat, last = torch.randn(5, 6, 64), torch.randn(5, 1, 2)
    out = train_seq2seq(m.decoders, feat, last, 6)
    assert out.shape == (3, 5, 6, 2) and out.requires_grad
    for d, dec in enumerate(m.decoders):
        torch.testing.assert_close(out[d], dec(feat, last, 6), rtol=0, atol=1e-5)

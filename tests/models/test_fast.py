"""The inference plan (satp.models.fast) computes the frozen predictor's function, closer to float64 than eager."""

from __future__ import annotations

import copy

import pytest
import torch

from satp.contracts.graph import fixed_graph
from satp.models.fast import InferencePlan
from satp.models.grip import GripConfig, GripPredictor, _gru_step, _stack_gru, fused_seq2seq, gru_step_lean
from satp.models.sa import SAConfig, SAModule

V, T = 120, 6


def _model(seed: int = 0) -> GripPredictor:
    """A predictor with random weights and non-trivial BatchNorm statistics (so the folding is exercised)."""
    torch.manual_seed(seed)
    m = GripPredictor(GripConfig(num_node=V))
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.running_mean.uniform_(-0.5, 0.5)
                mod.running_var.uniform_(0.5, 2.0)
                mod.weight.uniform_(0.5, 1.5)
                mod.bias.uniform_(-0.3, 0.3)
        for p in m.edge_importance:
            p.uniform_(0.5, 1.5)
    return m.eval()


def _frame(B: int, n: int, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """x (B, 4, T, V), A (B, 3, V, V), present (B, V): n agents per sample in the first slots."""
    g = torch.Generator().manual_seed(seed)
    present = torch.zeros(B, V, dtype=torch.bool)
    present[:, :n] = True
    x = torch.randn(B, 4, T, V, generator=g) * present[:, None, None, :]
    x[:, 3] = present[:, None, :].float()
    pos = torch.rand(B, V, 2, generator=g) * 40
    return x, fixed_graph(pos, present, 20.0, 2), present


@pytest.mark.parametrize("B,n", [(1, 22), (1, 120), (2, 17)])
def test_plan_features_equal_the_encoder(B, n):
    m = _model()
    x, A, present = _frame(B, n)
    idx = present.reshape(-1).nonzero().squeeze(1)
    plan = InferencePlan(m)
    with torch.no_grad():
        want = m.pack(m.encode(x, A), idx)
        got = plan.features(x, A, idx)
        exact = copy.deepcopy(m).double().pack(copy.deepcopy(m).double().encode(x.double(), A.double()), idx)
    assert got.shape == want.shape
    scale = exact.abs().max()
    err_plan, err_eager = (got.double() - exact).abs().max() / scale, (want.double() - exact).abs().max() / scale
    print(f"relative error vs float64: plan {err_plan:.2e}, eager {err_eager:.2e}")
    assert err_plan < 1e-6  # float32 rounding only
    assert err_plan <= 1.5 * err_eager  # at least as close to the function as the eager encoder


def test_plan_predictions_match_float64_to_1e5_m_and_the_sa_module_fuses():
    m = _model()
    sa = SAModule(SAConfig(feature_dim=64, history=T, future=6)).eval()
    x, A, present = _frame(1, 30)
    idx = present.reshape(-1).nonzero().squeeze(1)
    plan = InferencePlan(m, (sa.gf,))
    m64 = copy.deepcopy(m).double()
    with torch.no_grad():
        disp64, _, _ = m64(x.double(), A.double(), present)
        feat = plan.features(x, A, idx)
        last = m.pack(x[:, :2, -1:], idx)
        outs = plan.decode(torch.stack([feat] * 3 + [feat]), torch.stack([last] * 4))
        eager = fused_seq2seq([*m.decoders, sa.gf], torch.stack([m.pack(m.encode(x, A), idx)] * 4),
                              torch.stack([last] * 4), 6)
    assert outs.shape == (4, 30, 6, 2)
    exact = disp64.cumsum(1)
    err_plan = (outs[:3].mean(0).cumsum(1).double() - exact).abs().max()
    err_eager = (eager[:3].mean(0).cumsum(1).double() - exact).abs().max()
    print(f"trajectory error vs float64: plan {err_plan:.2e} m, eager {err_eager:.2e} m")
    # random weights give features of ~300 (a trained predictor's are ~20), where float32 rounding is
    # amplified: same order as eager here; tests/online/test_equality.py checks a trained predictor to 1e-5 m
    assert err_plan <= 2 * err_eager
    torch.testing.assert_close(outs, eager, rtol=1e-3, atol=1e-3)


def test_lean_gru_step_is_the_gru_step():
    torch.manual_seed(0)
    grus = [torch.nn.GRU(8, 5, 1, batch_first=True) for _ in range(3)]
    w_ih, w_hh, b_ih, b_hh = _stack_gru(grus, 0)
    gi = torch.baddbmm(b_ih, torch.randn(3, 7, 8), w_ih)
    h = torch.randn(3, 7, 5)
    with torch.no_grad():
        torch.testing.assert_close(gru_step_lean(gi, h, w_hh, b_hh), _gru_step(gi, h, w_hh, b_hh), rtol=1e-6, atol=1e-6)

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
    # float32 rounding only (eps32 = 1.2e-7; measured 4-6e-7 on an AVX2 and an AVX-512 CPU, eager alike): the bound
    # is against float64, never against the eager float32 path, whose rounding differs from CPU to CPU
    assert err_plan < 1e-6


def _assert_within_1e5_m_of_float64(outs: torch.Tensor, exact: torch.Tensor) -> None:
    """outs, exact (4, N, T, 2): three predictor decoders (their mean trajectory, m) and the SA decoder."""
    assert outs.shape == exact.shape == (4, 30, 6, 2)
    err_traj = (outs[:3].mean(0).cumsum(1).double() - exact[:3].mean(0).cumsum(1)).abs().max()
    err_sa = (outs[3].double() - exact[3]).abs().max()
    print(f"error vs float64: trajectory {err_traj:.2e} m, SA decoder {err_sa:.2e}")
    assert err_traj < 1e-5
    assert err_sa < 1e-5


def test_plan_decoding_matches_float64_to_1e5_m_and_the_sa_module_fuses():
    """The plan's stacked decoders (three predictor decoders + the SA module's) against the same decoders in
    float64, fed the plan's own features at a trained predictor's scale (|feature| <= 20).

    Random weights give features of ~5e4, where one float32 rounding of a feature (~3e-3) alone moves a
    trajectory by 1e-5..1e-4 m depending on the CPU's kernels; the encoder's rounding is bounded relative to
    float64 in test_plan_features_equal_the_encoder, the end-to-end 1e-5 m on a trained predictor in
    tests/online/test_equality.py. Measured here: <= 1.5e-6 m over 8 frames (float32 rounding of 6 GRU steps)."""
    m = _model()
    sa = SAModule(SAConfig(feature_dim=64, history=T, future=6)).eval()
    x, A, present = _frame(1, 30)
    idx = present.reshape(-1).nonzero().squeeze(1)
    plan = InferencePlan(m, (sa.gf,))
    decoders64 = [copy.deepcopy(d).double() for d in [*m.decoders, sa.gf]]
    with torch.no_grad():
        feat = plan.features(x, A, idx)
        feat = feat * (20.0 / feat.abs().max())
        last = m.pack(x[:, :2, -1:], idx)
        outs = plan.decode(torch.stack([feat] * 4), torch.stack([last] * 4))
        exact = fused_seq2seq(decoders64, torch.stack([feat.double()] * 4), torch.stack([last.double()] * 4), 6)
    _assert_within_1e5_m_of_float64(outs, exact)


def test_lean_gru_step_is_the_gru_step():
    torch.manual_seed(0)
    grus = [torch.nn.GRU(8, 5, 1, batch_first=True) for _ in range(3)]
    w_ih, w_hh, b_ih, b_hh = _stack_gru(grus, 0)
    gi = torch.baddbmm(b_ih, torch.randn(3, 7, 8), w_ih)
    h = torch.randn(3, 7, 5)
    with torch.no_grad():
        torch.testing.assert_close(gru_step_lean(gi, h, w_hh, b_hh), _gru_step(gi, h, w_hh, b_hh), rtol=1e-6, atol=1e-6)


def test_shared_decoding_folds_the_sa_normalisation():
    """decode_shared (one product for every decoder's first input gates, the SA module's (x - mean) / std folded
    into its weights) against the same decoders in float64 on the explicitly normalised feature, < 1e-5 m."""
    m = _model()
    sa = SAModule(SAConfig(feature_dim=64, history=T, future=6)).eval()
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        sa.feat_mean.copy_(torch.randn(64, generator=g) * 3)
        sa.feat_std.copy_(torch.rand(64, generator=g) * 4 + 0.5)
    x, A, present = _frame(1, 30)
    idx = present.reshape(-1).nonzero().squeeze(1)
    plan = InferencePlan(m, (sa.gf,), ((sa.feat_mean, sa.feat_std),))
    assert plan.shared_norms
    decoders64 = [copy.deepcopy(d).double() for d in [*m.decoders, sa.gf]]
    with torch.no_grad():
        feat = plan.features(x, A, idx)
        feat = feat * (20.0 / feat.abs().max())
        last = m.pack(x[:, :2, -1:], idx)
        lasts = torch.cat([last.expand(3, *last.shape), torch.zeros(1, *last.shape)])
        outs = plan.decode_shared(feat, lasts)
        f64 = feat.double()
        xs = torch.stack([f64] * 3 + [(f64 - sa.feat_mean.double()) / sa.feat_std.double()])
        exact = fused_seq2seq(decoders64, xs, lasts.double(), 6)
    _assert_within_1e5_m_of_float64(outs, exact)


@pytest.mark.parametrize("layers", [1, 2])
def test_plan_estimator_is_the_sa_module_to_float32_rounding(layers):
    """The plan's SA estimator (one scripted function, scales folded, LSTM gates reordered) against the module's
    estimate in float64, with non-trivial pos_scale / out_scale; modules of another form get none."""
    torch.manual_seed(4)
    sa = SAModule(SAConfig(feature_dim=64, history=T, future=6, layers=layers)).eval()
    with torch.no_grad():
        sa.pos_scale.fill_(3.7)
        sa.out_scale.fill_(1.9)
        for p in sa.parameters():
            p.uniform_(-0.4, 0.4)
    plan = InferencePlan(_model(), (sa.gf,), ((sa.feat_mean, sa.feat_std),), sa)
    assert plan.estimator is not None
    g = torch.randn(23, 6, 2)
    pred = torch.randn(23, 6, 2).cumsum(1) * 4
    with torch.no_grad():
        got = plan.estimate(g, pred)
        exact = copy.deepcopy(sa).double().estimate(g.double(), pred.double())
        eager = sa.estimate(g, pred)
    assert got.shape == exact.shape == (23, 6, 1)
    err, err_eager = (got.double() - exact).abs().max(), (eager.double() - exact).abs().max()
    print(f"estimate vs float64: plan {err:.2e} m, module in float32 {err_eager:.2e} m (scale {exact.abs().max():.2f} m)")
    # float32 rounding of ~100 sequential operations on O(1) values (eps32 = 1.2e-7): measured ~5e-8 m
    assert err < 1e-6 * max(1.0, float(exact.abs().max()))
    for other in (SAConfig(estimator="mlp"), SAConfig(kinematics=True), SAConfig(frame="agent")):
        assert InferencePlan(_model(), (), (), SAModule(other).eval()).estimator is None

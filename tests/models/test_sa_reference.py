"""Reference outputs of the self-awareness module in every fusion x estimator x label configuration.

A seeded tiny module (non-trivial normalisation buffers, pos_scale != 1,
out_scale != 1, weights redrawn so the final ReLU clips some outputs) is run on
a fixed input, and its output is recomputed in :mod:`tests._reference` from the
module's own weights by a plain transcription of Sec. III-B / Fig. 2 (GRU,
LSTM, Conv1d equations written out in float64). That pins the fusion order
([processed feature, pred]), every activation, the pos_scale / out_scale
scaling and the label forms (:func:`step_estimates`, :func:`make_label`,
:func:`scores`, :func:`sa_loss` with its mask).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from satp.models.sa import (ESTIMATORS, FUSIONS, LABEL_DIM, LABELS, SAConfig, SAModule, make_label, sa_loss,
                            scores, step_estimates)
from tests import _reference as R

torch.set_num_threads(1)
CONFIGS = [(f, e, lab) for f in FUSIONS for e in ESTIMATORS for lab in LABELS]
F_DIM, T_H, T_F, N = 5, 4, 6, 7
POS_SCALE = 2.5


def tiny_module(fusion: str, estimator: str, label: str, seed: int = 0) -> SAModule:
    torch.manual_seed(seed)
    cfg = SAConfig(feature_dim=F_DIM, history=T_H, future=T_F, fusion=fusion, estimator=estimator, label=label,
                   gf_hidden=4, gf_layers=2, hidden=6, layers=2)
    m = SAModule(cfg)
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(0.0, 0.6)
        m.feat_mean.copy_(torch.linspace(-1.0, 1.5, F_DIM))
        m.feat_std.copy_(torch.linspace(0.5, 2.0, F_DIM))
        m.pos_scale.fill_(POS_SCALE)
        m.out_scale.copy_(torch.tensor([1.7]) if LABEL_DIM[label] == 1 else torch.tensor([1.3, 0.6]))
        # decoder bias: about 80 % of each output value above the final ReLU on the fixed input, 20 % below
        m.decoder.bias.zero_()
        pre = R.sa_forward(m, *fixed_input(), pre_relu=True).reshape(-1, LABEL_DIM[label])
        m.decoder.bias.copy_(-torch.quantile(pre, 0.2, dim=0).float() + 1e-3)
    return m.eval()


def fixed_input(seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    feature = torch.randn(N, T_H, F_DIM, generator=g) * 2.0 + 0.5
    pred = torch.cumsum(torch.randn(N, T_F, 2, generator=g) * 1.5 + 0.8, dim=1)  # metres, |pred| >> 1
    return feature, pred


@pytest.mark.parametrize("fusion,estimator,label", CONFIGS)
def test_module_output_equals_transcription(fusion, estimator, label):
    m = tiny_module(fusion, estimator, label)
    feature, pred = fixed_input()
    with torch.no_grad():
        out = m(feature, pred)
    ref = R.sa_forward(m, feature, pred)
    assert out.shape == ref.shape == (N, T_F, LABEL_DIM[label])
    frac = float((ref > 0).double().mean())
    assert 0.6 < frac < 0.95, f"fixture degenerate: only {frac:.0%} of outputs above the ReLU"
    torch.testing.assert_close(out.double(), ref, rtol=1e-5, atol=1e-5)
    # the per-step estimate (Euclidean error, metres) and the ADE / FDE scores of that output
    est = step_estimates(out, label)
    est_ref = R.step_estimate(ref.numpy(), label)
    np.testing.assert_allclose(est.double().numpy(), est_ref, rtol=1e-5, atol=1e-5)
    s_ade, s_fde = scores(est)
    np.testing.assert_allclose(s_ade.double().numpy(), est_ref.mean(1), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(s_fde.double().numpy(), est_ref[:, T_F - 1], rtol=1e-5, atol=1e-5)


def test_reference_fixture_clips_some_outputs():
    """In every configuration some outputs sit below the final ReLU, so it is pinned too."""
    feature, pred = fixed_input()
    clipped = [bool((R.sa_forward(tiny_module(*c), feature, pred) == 0).any()) for c in CONFIGS]
    assert all(clipped)


@pytest.mark.parametrize("fusion", FUSIONS)
def test_prediction_enters_divided_by_pos_scale(fusion):
    """pred / pos_scale: scaling pred and pos_scale together leaves the output unchanged (gf: pred unused)."""
    m = tiny_module(fusion, "lstm", "distance")
    feature, pred = fixed_input()
    with torch.no_grad():
        a = m(feature, pred)
        m.pos_scale.mul_(3.0)
        b = m(feature, pred * 3.0)
        c = m(feature, pred)
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    assert torch.equal(a, c) == (fusion == "gf")


@pytest.mark.parametrize("label", LABELS)
def test_labels_equal_loop_transcription(label):
    g = torch.Generator().manual_seed(3)
    pred = torch.randn(4, T_F, 2, generator=g, dtype=torch.float64) * 2
    gt = torch.randn(4, T_F, 2, generator=g, dtype=torch.float64) * 2
    np.testing.assert_allclose(make_label(pred, gt, label).numpy(), R.label_ref(pred.numpy(), gt.numpy(), label),
                               rtol=1e-12, atol=1e-12)


def test_distance_estimate_is_the_output_itself():
    out = torch.tensor([[[0.5], [1.25], [3.0]]])
    assert step_estimates(out, "distance").tolist() == [[0.5, 1.25, 3.0]]
    sa, sf = scores(step_estimates(out, "distance"))
    assert sa.item() == pytest.approx(4.75 / 3) and sf.item() == 3.0


def test_sa_loss_mask_hand_values():
    """Eq. 2 over the valid steps only: mean over D of |label - est|, averaged over valid (agent, step)."""
    out = torch.zeros(2, 3, 2)
    label = torch.tensor([[[1.0, 3.0], [100.0, 100.0], [2.0, 2.0]],
                          [[50.0, 50.0], [50.0, 50.0], [50.0, 50.0]]])
    mask = torch.tensor([[True, False, True], [False, False, False]])
    # valid steps: agent 0 steps 1 and 3, per-step means 2 and 2 -> 2
    assert float(sa_loss(out, label, mask)) == pytest.approx(2.0)
    assert float(sa_loss(out, label, torch.zeros(2, 3, dtype=torch.bool))) == 0.0
    # float mask (joint training passes a bool mask; a 0/1 float one must give the same)
    assert float(sa_loss(out, label, mask.float())) == pytest.approx(2.0)
    # no mask: every step counts: (2 + 100 + 2 + 3 * 50) / 6
    assert float(sa_loss(out, label)) == pytest.approx(254 / 6)
    # non-zero estimates: |label - est| on the valid steps
    est = torch.full((2, 3, 2), 1.5)
    assert float(sa_loss(est, label, mask)) == pytest.approx(((0.5 + 1.5) / 2 + 0.5) / 2)


def test_fit_normalisation_equals_numpy():
    torch.manual_seed(0)
    m = SAModule(SAConfig(feature_dim=F_DIM, history=T_H, future=T_F, label="position", gf_hidden=4, hidden=6))
    g = np.random.default_rng(5)
    feature = g.normal(2.0, 3.0, size=(9, T_H, F_DIM))
    feature[..., 2] = 4.0  # a constant channel: std clamped to 1e-3
    pred = g.normal(0.0, 4.0, size=(9, T_F, 2))
    label = np.abs(g.normal(0.0, 2.0, size=(9, T_F, 2)))
    m.fit_normalisation(torch.tensor(feature, dtype=torch.float32), torch.tensor(pred, dtype=torch.float32),
                        torch.tensor(label, dtype=torch.float32))
    f = feature.reshape(-1, F_DIM)
    std = np.maximum(f.std(0, ddof=0), 1e-3)
    np.testing.assert_allclose(m.feat_mean.numpy(), f.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(m.feat_std.numpy(), std, rtol=1e-4, atol=1e-6)
    assert m.pos_scale.item() == pytest.approx(np.sqrt((pred ** 2).mean()), rel=1e-5)
    np.testing.assert_allclose(m.out_scale.numpy(), label.reshape(-1, 2).mean(0), rtol=1e-5)


def test_estimate_over_a_cache_equals_transcription(tmp_path):
    """satp.stages.sa.estimate (what the diagnostics table holds) = the transcription on the cached rows."""
    import satp.stages.sa as S
    from satp.stages.cache import cache_predictor
    from satp.contracts.cache_store import CacheStore
    from satp.models.simple import GRUPredictor
    from tests._dummies import make_windows

    w = make_windows(tmp_path / "w", n_samples=4, V=5, seed=8, target_policy="t0")
    torch.manual_seed(0)
    cache_predictor(GRUPredictor(hidden=F_DIM).eval(), w, tmp_path / "cache", quiet=True)
    store = CacheStore(tmp_path / "cache")
    for label in ("position", "velocity"):
        m = tiny_module("concat", "lstm", label)  # the module does not depend on the history length
        got = S.estimate(m, store)
        feat = torch.from_numpy(np.array(store.array("graph_features")))
        pred = torch.from_numpy(np.array(store.array("pred")))
        ref = R.step_estimate(R.sa_forward(m, feat, pred).numpy(), label)
        np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)

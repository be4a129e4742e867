"""Stage-2 variants beyond the paper (agent frame, own kinematics) and the time-blocked val holdout."""

from __future__ import annotations

import math

import numpy as np
import polars as pl
import pytest
import torch

from satp.models.sa import SAConfig, SAModule, heading_rotation
from satp.stages.sa import parse_variant, time_block_holdout, variant_name


def _rot(theta: float) -> torch.Tensor:
    c, s = math.cos(theta), math.sin(theta)
    return torch.tensor([[c, s], [-s, c]])  # row vectors: x @ R rotates by +theta


@pytest.mark.parametrize("heading", [0.0, 0.7, -2.5, math.pi])
def test_heading_rotation_puts_the_last_step_on_the_x_axis(heading):
    step = torch.tensor([math.cos(heading), math.sin(heading)])
    hist = torch.stack([-(5 - k) * step for k in range(6)])[None]  # moving along `heading`, last position 0
    R = heading_rotation(hist)
    np.testing.assert_allclose((step[None] @ R[0]).numpy(), [[1.0, 0.0]], atol=1e-6)


def test_heading_falls_back_to_the_whole_history_then_to_no_rotation():
    hist = torch.zeros(2, 6, 2)
    hist[0, 0] = torch.tensor([0.0, -3.0])  # last step 0 m, whole history 3 m along +y
    R = heading_rotation(hist)
    np.testing.assert_allclose((torch.tensor([[0.0, 1.0]]) @ R[0]).numpy(), [[1.0, 0.0]], atol=1e-6)
    np.testing.assert_allclose(R[1].numpy(), np.eye(2), atol=0)  # standing still: identity


def _module(**kw) -> SAModule:
    torch.manual_seed(0)
    m = SAModule(SAConfig(**kw)).eval()
    with torch.no_grad():
        m.pos_scale.fill_(2.0)
    return m


def test_agent_frame_estimates_do_not_depend_on_the_road_direction():
    torch.manual_seed(1)
    feat, pred, hist = torch.randn(5, 6, 64), torch.randn(5, 6, 2) * 3, torch.cumsum(torch.randn(5, 6, 2), 1)
    hist = hist - hist[:, -1:]
    R = _rot(1.1)
    for kw, invariant in (({"frame": "agent"}, True), ({"frame": "agent", "kinematics": True}, True),
                          ({}, False), ({"kinematics": True}, False)):
        m = _module(**kw)
        with torch.no_grad():
            a, b = m(feat, pred, hist), m(feat, pred @ R, hist @ R)
        assert torch.allclose(a, b, atol=1e-5) == invariant, kw


def test_kinematics_adds_the_history_inputs_and_needs_hist():
    base, kin = _module(), _module(kinematics=True)
    n = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert n(kin) - n(base) == 12 * 50  # 2 T_h more inputs to Linear(C, 50)
    with pytest.raises(ValueError, match="needs hist"):
        kin(torch.randn(2, 6, 64), torch.randn(2, 6, 2))
    with pytest.raises(ValueError, match="needs label 'distance'"):
        SAConfig(frame="agent", label="position")


def test_paper_variant_ignores_hist():
    m = _module()
    feat, pred = torch.randn(3, 6, 64), torch.randn(3, 6, 2)
    with torch.no_grad():
        assert torch.equal(m(feat, pred), m(feat, pred, torch.randn(3, 6, 2)))


@pytest.mark.parametrize("kw,name", [
    ({}, "concat-lstm-distance"),
    ({"frame": "agent"}, "concat-lstm-distance-agent"),
    ({"frame": "agent", "kinematics": True, "source": "val"}, "concat-lstm-distance-agent-kin-src_val"),
    ({"estimator": "mlp", "kinematics": True}, "concat-mlp-distance-kin"),
])
def test_variant_names_round_trip(kw, name):
    assert variant_name(**kw) == name
    p = parse_variant(name)
    assert (p["frame"], p["kinematics"], p["source"]) == (kw.get("frame", "world"), kw.get("kinematics", False),
                                                         kw.get("source", "train"))


def test_time_block_holdout_hand_worked():
    # one record, t0 = 0, 1.5, ..., 28.5 s (20 samples, stride 1.5 s); 6+6 frames at 2 Hz: W = 6 s,
    # a window spans [t0 - 2.5, t0 + 3]. Hold out the last 20 % (4 samples): t0 >= 24.
    # Fit: t0 + 3 + 6 <= 24 - 2.5  ->  t0 <= 12.5  ->  t0 = 0 .. 12 (9 samples); the rest is the gap.
    s = pl.DataFrame({"sample_id": range(20), "record": ["r"] * 20, "t0": [1.5 * k for k in range(20)]})
    parts = time_block_holdout(s, 0.2, hz=2.0, history=6, future=6).sort("sample_id")["part"].to_list()
    assert parts == ["fit"] * 9 + ["gap"] * 7 + ["hold"] * 4
    # no fitted window touches a held-out one
    t0 = s["t0"].to_numpy()
    fit, hold = t0[:9], t0[16:]
    assert (fit + 3.0 + 6.0).max() <= (hold - 2.5).min()


def test_time_block_holdout_is_per_record():
    s = pl.DataFrame({"sample_id": range(10), "record": ["a"] * 5 + ["b"] * 5,
                      "t0": [0.0, 10, 20, 30, 40] * 2})
    parts = time_block_holdout(s, 0.2, hz=2.0, history=6, future=6).sort("sample_id")["part"].to_list()
    assert parts == ["fit", "fit", "fit", "gap", "hold"] * 2


# -- the full module (fusion "full", issue 29) and its zeroed-graph ablation ------------------------------------
FULL_KW = {"fusion": "full", "estimator": "mlp", "frame": "agent", "kinematics": True}


def _inputs(n=5, seed=1):
    g = torch.Generator().manual_seed(seed)
    feat, pred = torch.randn(n, 6, 64, generator=g), torch.randn(n, 6, 2, generator=g) * 3
    hist = torch.cumsum(torch.randn(n, 6, 2, generator=g), 1)
    return feat, pred, hist - hist[:, -1:]


def test_full_module_shapes_and_parameters():
    m = _module(**FULL_KW)
    assert m.gf is None and m.cfg.full_dim == 6 * 64 + 12 + 12 + (5 + 4 + 4 + 6 + 5 + 1)
    out = m(*_inputs())
    assert out.shape == (5, 6, 1) and bool((out >= 0).all())
    n = sum(p.numel() for p in m.parameters())
    assert n == (433 * 256 + 256) + (256 * 256 + 256) + (256 * 6 + 6)
    with pytest.raises(ValueError, match="needs hist"):
        m(torch.randn(2, 6, 64), torch.randn(2, 6, 2))


def test_nograph_ignores_the_graph_feature_exactly_and_full_does_not():
    feat, pred, hist = _inputs()
    other = torch.randn(feat.shape, generator=torch.Generator().manual_seed(9)) * 10
    with torch.no_grad():
        full, nog = _module(**FULL_KW), _module(**FULL_KW, graph=False)
        assert torch.equal(nog(feat, pred, hist), nog(other, pred, hist))
        assert not torch.allclose(full(feat, pred, hist), full(other, pred, hist))


def test_full_module_is_rotation_invariant():
    feat, pred, hist = _inputs()
    R = _rot(-0.8)
    m = _module(**FULL_KW)
    with torch.no_grad():
        torch.testing.assert_close(m(feat, pred, hist), m(feat, pred @ R, hist @ R), atol=1e-5, rtol=1e-5)


def test_full_inputs_kinematics_hand_worked():
    from satp.models.sa import full_inputs

    # history along +x at 1 m per step, then a 90 degree left turn at 2 m per step in the prediction
    hist = torch.tensor([[[-5.0, 0], [-4, 0], [-3, 0], [-2, 0], [-1, 0], [0, 0]]])
    pred = torch.tensor([[[2.0, 0], [2, 2], [2, 4], [2, 6], [2, 8], [2, 10]]])
    v = full_inputs(pred, hist, torch.tensor(2.0))[0]
    assert v.shape == (12 + 12 + 25,)
    torch.testing.assert_close(v[:12], (hist / 2).flatten())
    torch.testing.assert_close(v[12:24], (pred / 2).flatten())
    k = v[24:]
    torch.testing.assert_close(k[:5], torch.ones(5))  # history step lengths
    torch.testing.assert_close(k[5:13], torch.zeros(8))  # no acceleration, no turn
    torch.testing.assert_close(k[13:19], torch.full((6,), 2.0))  # predicted step lengths
    torch.testing.assert_close(k[19:24], torch.tensor([math.pi / 2, 0, 0, 0, 0]))
    assert float(k[24]) == pytest.approx(12.0)  # predicted path length


def test_full_variant_names_and_refusals():
    assert variant_name(**FULL_KW) == "full-mlp-distance-agent-kin"
    assert variant_name(**FULL_KW, graph=False) == "full-mlp-distance-agent-kin-nograph"
    p = parse_variant("full-mlp-distance-agent-kin-nograph-seed2")
    assert (p["fusion"], p["graph"], p["seed"], p["frame"], p["kinematics"]) == ("full", False, 2, "agent", True)
    assert parse_variant("full-mlp-distance-agent-kin")["graph"] is True
    with pytest.raises(ValueError, match="only full-mlp-distance-agent-kin"):
        variant_name("full", "lstm", frame="agent", kinematics=True)
    with pytest.raises(ValueError, match="needs fusion 'full'"):
        variant_name(graph=False)
    with pytest.raises(ValueError, match="needs fusion 'full'"):
        SAConfig(graph=False)

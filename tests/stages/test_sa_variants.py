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

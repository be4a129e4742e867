"""Scenario labels (satp.data.scenario), the per-track bootstrap and the real Tianjin meta."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from satp.eval import metrics as M
from satp.eval.slices import sas_cluster_bootstrap
from satp.data.scenario import crossing_expr, violation_expr, window_maneuver

TIANJIN = Path(__file__).resolve().parents[3] / "shared" / "data" / "sind" / "Tianjin" / "8_2_1"


def test_crossing_and_violation_enums():
    raw = pl.DataFrame({
        "c": ["StraightCross", " LeftTurn", "RightTurn ", "Others", "straight_cross", "Diagonal", "", None],
        "v": ["No violation of traffic lights", "red-light running", "yellow-light running ", " Red-light running",
              "none", "speeding", "", None],
    })
    out = raw.select(crossing_expr("c").alias("c"), violation_expr("v").alias("v"))
    assert out["c"].to_list() == ["straight", "left_turn", "right_turn", "other", "straight", "unknown", None, None]
    assert out["v"].to_list() == ["none", "red_light", "yellow_light", "red_light", "none", "unknown", None, None]


def _arc(turn_deg: float, length: float = 20.0, T: int = 6) -> np.ndarray:
    """Future positions (T, 2) along a circular arc from the origin heading +x, turning by turn_deg (+ = left)."""
    s = np.linspace(length / T, length, T)
    if abs(turn_deg) < 1e-9:
        return np.stack([s, np.zeros(T)], 1)
    k = np.radians(turn_deg) / length  # curvature
    return np.stack([np.sin(k * s) / k, (1 - np.cos(k * s)) / k], 1)


def test_window_maneuver_hand_cases():
    fut = np.stack([_arc(0), _arc(10), _arc(90), _arc(-90), _arc(-45), _arc(179, length=15),
                    np.full((6, 2), 0.3), _arc(90, length=1.5)])
    lab = window_maneuver(np.zeros((len(fut), 2)), fut)
    assert lab.tolist() == ["straight", "straight", "left", "right", "right", "uturn_or_stationary",
                            "uturn_or_stationary", "uturn_or_stationary"]
    # translation invariant, and mirrored y flips left / right
    off = np.array([100.0, -50.0])
    assert window_maneuver(np.tile(off, (len(fut), 1)), fut + off).tolist() == lab.tolist()
    mir = window_maneuver(np.zeros((2, 2)), fut[2:4] * np.array([1, -1]))
    assert mir.tolist() == ["right", "left"]
    with pytest.raises(ValueError, match="expected p0"):
        window_maneuver(np.zeros((2, 3)), fut[:2])


@pytest.mark.parametrize("seed", [0, 1])
def test_cluster_bootstrap_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = 60
    e = rng.gamma(2.0, 1.0, n).round(1)  # ties on purpose
    s = (e + rng.normal(0, 1.0, n)).round(1)
    c = rng.integers(0, 15, n)
    lo, hi = sas_cluster_bootstrap(e, s, c, n_boot=300, seed=7)
    # the same replicates drawn by hand: tracks with replacement, every agent of a drawn track copied
    rng2 = np.random.default_rng(7)
    u, inv = np.unique(c, return_inverse=True)
    ref = []
    draws = rng2.integers(0, len(u), size=(300, len(u)))
    for d in draws:
        cnt = np.bincount(d, minlength=len(u))[inv]
        ee, ss = np.repeat(e, cnt), np.repeat(s, cnt)
        if ee.max() > ee.min():
            ref.append(M.sas(ee, ss))
    rlo, rhi = np.percentile(ref, [2.5, 97.5])
    assert lo == pytest.approx(rlo, abs=1e-10) and hi == pytest.approx(rhi, abs=1e-10)
    assert lo <= M.sas(e, s) <= hi


def test_cluster_bootstrap_edges():
    assert np.isnan(sas_cluster_bootstrap([1.0, 1.0], [0.0, 1.0], ["a", "b"], n_boot=20)[0])  # SAS undefined
    assert np.isnan(sas_cluster_bootstrap([1.0, 2.0], [0.0, 1.0], ["a", "b"], n_boot=0)[0])
    # one cluster per agent = the agent bootstrap's distribution (same estimator, other draws)
    rng = np.random.default_rng(3)
    e = rng.gamma(2, 1, 400)
    s = e + rng.normal(0, 0.5, 400)
    lo, hi = sas_cluster_bootstrap(e, s, np.arange(400), n_boot=400, seed=1)
    lo2, hi2 = M.sas_bootstrap(e, s, n_boot=400, seed=1)
    assert abs(lo - lo2) < 0.03 and abs(hi - hi2) < 0.03


@pytest.mark.skipif(not (TIANJIN / "Veh_tracks_meta.csv").exists(), reason="real SinD sample not in ../shared/data")
def test_tianjin_meta_crossing_and_violation(tmp_path):
    from satp.data.ingest import ingest_sind
    from satp.contracts.tables import scan

    raw = tmp_path / "raw" / "Tianjin" / "8_2_1"  # a copy: nothing is ever written into ../shared/data
    raw.mkdir(parents=True)
    shutil.copy(TIANJIN / "Veh_tracks_meta.csv", raw)
    ingest_sind(tmp_path / "raw", tmp_path / "data")
    vm = scan(tmp_path / "data" / "vehicle_meta").collect()
    assert vm.height == 611
    cnt = dict(vm.group_by("cross_type_raw").len().rows())
    assert cnt == {"StraightCross": 282, "RightTurn": 160, "LeftTurn": 141, "Others": 28}
    assert dict(vm.group_by("crossing").len().rows()) == {"straight": 282, "right_turn": 160, "left_turn": 141,
                                                          "other": 28}
    assert dict(vm.group_by("violation").len().rows()) == {"none": 495, "red_light": 101, "yellow_light": 15}
    raw_v = dict(vm.group_by("signal_violation_raw").len().rows())
    assert raw_v["yellow-light running "] == 15  # the trailing space of the real file is kept in the raw column
    assert dict(vm.group_by("signal_violation_behavior").len().rows())["yellow-light running"] == 15

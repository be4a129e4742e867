"""No-learning floors: hand-worked kinematic features, scores recomputed by loops, the fitted floor's rows."""

from __future__ import annotations

import math

import numpy as np
import polars as pl
import pytest
import torch

from satp.stages import floors as F
from satp.stages.cache import build_cache
from satp.contracts.cache_store import CacheStore
from satp.eval.metrics import sas
from satp.stages.predictor import train_predictor
from satp.contracts.window_store import WindowStore
from tests._dummies import make_windows


def test_kinematic_features_hand_worked():
    """One agent: steps (1,0), (1,0), (1,1) m per 0.5 s; headings 0, 0, pi/4; two neighbours."""
    feats = np.zeros((1, 4, 4))
    feats[0, 0] = [0, 1, 1, 1]  # dx; the first step is 0 by construction
    feats[0, 1] = [0, 0, 0, 1]  # dy
    feats[0, 2] = [0, 0, 0, math.pi / 4]
    feats[0, 3] = 1.0
    hist_last = np.array([[[0.0, 3.0, 4.0, 0.0], [0.0, 4.0, 0.0, 20.0]]])  # slots at 0, 5, 4 and 20 m from slot 0
    present = np.array([[True, True, True, False]])
    pred = np.array([[[3.0, 4.0], [3.0, 4.0], [6.0, 8.0]]])  # 5 m, 0 m, 5 m
    out = F.kinematic_features(feats, hist_last, present, np.array([0]), pred, np.array([2]), hz=2.0, radius=5.0)
    assert out["speed"][0] == pytest.approx(math.sqrt(2) / 0.5)
    assert out["accel"][0] == pytest.approx(1.0 / 0.25)  # |(1,1) - (1,0)| / dt^2
    assert out["heading_change"][0] == pytest.approx(math.pi / 4)
    assert out["curvature"][0] == pytest.approx((math.pi / 4) / (math.sqrt(2) + 1.0))
    assert out["neighbours"][0] == 1  # 5 m is not within the radius (strict, like the graph); 4 m is; 20 m absent
    assert out["path_length"][0] == pytest.approx(10.0)
    assert out["group"][0] == 2


def test_unobserved_steps_give_zero_not_garbage():
    feats = np.zeros((1, 4, 4))
    feats[0, 0] = [0, 1, 1, 1]
    feats[0, 3] = [1, 1, 0, 1]  # the step before t0 unobserved
    out = F.kinematic_features(feats, np.zeros((1, 2, 1)), np.ones((1, 1), bool), np.array([0]),
                               np.zeros((1, 2, 2)), np.array([0]), hz=2.0, radius=5.0)
    assert out["speed"][0] == 0 and out["accel"][0] == 0 and out["heading_change"][0] == 0


def test_heading_change_wraps():
    feats = np.zeros((1, 4, 3))
    feats[0, 0] = [0, 1, 1]
    feats[0, 2] = [math.pi - 0.1, 0, -math.pi + 0.1]
    feats[0, 3] = 1
    out = F.kinematic_features(feats, np.zeros((1, 2, 1)), np.ones((1, 1), bool), np.array([0]),
                               np.zeros((1, 1, 2)), np.array([0]), hz=2.0, radius=5.0)
    assert out["heading_change"][0] == pytest.approx(0.2)


@pytest.fixture(scope="module")
def cached_run(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("floors")
    make_windows(root / "data" / "windows", n_samples=18, V=8, seed=5)
    run = root / "run"
    train_predictor(root / "data", run, epochs=1, batch_size=4, device="cpu", quiet=True)
    build_cache(run, device="cpu", quiet=True)
    F.run_floors(run)
    return root / "data", run


def test_simple_floors_equal_a_loop_over_agents(cached_run):
    data, run = cached_run
    store, win = CacheStore(run / "cache"), WindowStore(data / "windows")
    idx = store.index.sort("row")
    feats, pred = win.array("features"), store.array("pred")
    speed, path = [], []
    for r, (sid, slot) in enumerate(zip(idx["sample_id"], idx["slot"])):  # independent, one agent at a time
        dx, dy, m = feats[sid, 0, -1, slot], feats[sid, 1, -1, slot], feats[sid, 3, -2:, slot]
        speed.append(math.hypot(dx, dy) * 2.0 if m.all() else 0.0)
        pts = [(0.0, 0.0)] + [tuple(p) for p in pred[r]]
        path.append(sum(math.dist(a, b) for a, b in zip(pts, pts[1:])))
    for m, want in (("floor_speed", speed), ("floor_path", path)):
        d = pl.read_parquet(run / "diagnostics" / f"{m}__default.parquet")
        got = d.filter(pl.col("step") == 1).sort("sample_id", "slot")
        order = idx.with_columns(pl.Series("want", want)).sort("sample_id", "slot")
        np.testing.assert_allclose(got["score_ade"].to_numpy(), order["want"].to_numpy(), rtol=1e-6, atol=1e-9)
        assert (d["pred_method"] == "predictor").all()
        assert d.group_by("sample_id", "slot").agg(pl.col("est").n_unique())["est"].max() == 1  # constant over steps


def test_fitted_floor_trains_on_the_stage2_training_rows_only(cached_run):
    from satp.io import read_parquet_metadata

    data, run = cached_run
    store = CacheStore(run / "cache")
    meta = read_parquet_metadata(run / "diagnostics" / "floor_fitted__default.parquet")
    assert meta["fit_rows"] == int((store.index["split"] == "train").sum())
    d = pl.read_parquet(run / "diagnostics" / "floor_fitted__default.parquet")
    assert d["est"].min() >= 0 and d["est"].n_unique() > 1


def test_rerun_is_skipped_and_byte_identical(cached_run):
    from satp.io import file_hash

    _, run = cached_run
    files = sorted((run / "diagnostics").glob("floor_*.parquet"))
    before = {f.name: (file_hash(f), f.stat().st_mtime_ns) for f in files}
    F.run_floors(run)
    assert {f.name: (file_hash(f), f.stat().st_mtime_ns) for f in files} == before
    F.run_floors(run, force=True)
    assert {f.name: file_hash(f) for f in files} == {k: v[0] for k, v in before.items()}


def test_fitted_floor_learns_a_learnable_signal():
    rng = np.random.default_rng(0)
    n = 3000
    X = np.column_stack([rng.uniform(0, 15, n), rng.uniform(0, 3, n), rng.normal(0, 0.3, n), rng.uniform(0, 1, n),
                         rng.integers(0, 4, n), rng.integers(0, 10, n), rng.uniform(0, 40, n)])
    err = (0.2 * X[:, :1] * np.arange(1, 7) / 6) * rng.lognormal(0, 0.1, (n, 6))  # grows with speed and horizon
    models = F.fit_floor(X[:2000], err[:2000])
    est = F.predict_floor(models, X[2000:])
    assert sas(err[2000:].mean(1), est.mean(1)) > 0.9 and sas(err[2000:, -1], est[:, -1]) > 0.9


def test_unknown_floor_is_an_error(cached_run):
    with pytest.raises(ValueError, match="unknown floor"):
        F.run_floors(cached_run[1], methods=["floor_magic"])

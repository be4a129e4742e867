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
    n, n_fit = 1000, 600  # 600 fitting rows: SAS 0.996 / 0.985 on the other 400 (3,000 / 2,000: 0.997 / 0.987)
    X = np.column_stack([rng.uniform(0, 15, n), rng.uniform(0, 3, n), rng.normal(0, 0.3, n), rng.uniform(0, 1, n),
                         rng.integers(0, 4, n), rng.integers(0, 10, n), rng.uniform(0, 40, n)])
    err = (0.2 * X[:, :1] * np.arange(1, 7) / 6) * rng.lognormal(0, 0.1, (n, 6))  # grows with speed and horizon
    models = F.fit_floor(X[:n_fit], err[:n_fit])
    est = F.predict_floor(models, X[n_fit:])
    assert sas(err[n_fit:].mean(1), est.mean(1)) > 0.9 and sas(err[n_fit:, -1], est[:, -1]) > 0.9


def test_unknown_floor_is_an_error(cached_run):
    with pytest.raises(ValueError, match="unknown floor"):
        F.run_floors(cached_run[1], methods=["floor_magic"])


# -- floor_gbt: full-history features, hand-worked ------------------------------------------------
from satp.stages import floor_features as FF  # noqa: E402


def _track(mask=(1, 1, 1, 1)):
    """Steps (1,0), (1,0), (1,1) m per 0.5 s; headings 0, 0, 0, pi/4."""
    f = np.zeros((1, 4, 4))
    f[0, 0], f[0, 1], f[0, 2], f[0, 3] = [0, 1, 1, 1], [0, 0, 0, 1], [0, 0, 0, math.pi / 4], mask
    return f


def test_history_kinematics_at_every_step():
    h = FF.history_kinematics(_track(), hz=2.0)
    r2 = math.sqrt(2)
    np.testing.assert_allclose(h["speed"][0], [2.0, 2.0, 2 * r2])
    np.testing.assert_allclose(h["accel"][0], [0.0, (2 * r2 - 2.0) / 0.5])  # signed, m/s^2
    np.testing.assert_allclose(h["dhead"][0], [0.0, 0.0, math.pi / 4])
    np.testing.assert_allclose(h["velocity"][0], [2.0, 2.0])
    assert h["hist_path"][0] == pytest.approx(2 + r2) and h["hist_observed"][0] == 4


def test_history_kinematics_unobserved_steps_are_missing_not_zero():
    h = FF.history_kinematics(_track(mask=(1, 1, 0, 1)), hz=2.0)  # step 2 unobserved: steps 2 and 3 undefined
    assert h["speed"][0, 0] == 2.0 and np.isnan(h["speed"][0, 1:]).all() and np.isnan(h["accel"][0]).all()
    assert h["dhead"][0, 0] == 0.0 and np.isnan(h["dhead"][0, 1:]).all() and np.isnan(h["velocity"][0]).all()
    assert h["hist_path"][0] == 1.0 and h["hist_observed"][0] == 3


def test_heading_change_per_step_wraps():
    f = np.zeros((1, 4, 3))
    f[0, 2], f[0, 3] = [math.pi - 0.1, -math.pi + 0.1, math.pi - 0.2], 1
    np.testing.assert_allclose(FF.history_kinematics(f, hz=2.0)["dhead"][0], [0.2, -0.3])


def _scene():
    """Own slot 0 at the origin moving +x at 2 m/s; slot 1 exactly 5 m away (3, 4); slot 2 4 m ahead
    coming back at 2 m/s; slot 3 absent, 1 m away."""
    pos = np.array([[[0.0, 3.0, 4.0, 1.0], [0.0, 4.0, 0.0, 0.0]]])
    step = np.array([[[1.0, 0.0, -1.0, 0.0], [0.0, 0.0, 0.0, 0.0]]])  # m per 0.5 s
    ok = np.ones((1, 4), bool)
    present = np.array([[True, True, True, False]])
    return pos, step, ok, present


def test_neighbours_count_nearest_and_closing_speed():
    pos, step, ok, present = _scene()
    n = FF.neighbour_features(pos, step, ok, present, np.array([0]), hz=2.0, radius=5.0)
    assert n["neighbours"][0] == 1  # 4 m is within, 5 m is not (strict, the graph's rule), absent never
    assert n["nearest"][0] == 4.0
    assert n["closing"][0] == pytest.approx(4.0)  # r = (4, 0), u = (-2, 0) - (2, 0): -(r . u) / |r| = 4 m/s
    n = FF.neighbour_features(pos, step, ok, present, np.array([2]), hz=2.0, radius=5.0)  # seen from slot 2
    assert n["neighbours"][0] == 2 and n["nearest"][0] == 4.0 and n["closing"][0] == pytest.approx(4.0)


def test_neighbours_undefined_are_missing():
    pos, step, ok, present = _scene()
    ok[0, 2] = False  # the nearest one's velocity unknown
    n = FF.neighbour_features(pos, step, ok, present, np.array([0]), hz=2.0, radius=5.0)
    assert n["nearest"][0] == 4.0 and np.isnan(n["closing"][0])
    alone = FF.neighbour_features(pos, step, ok, np.array([[True, False, False, False]]), np.array([0]), 2.0, 5.0)
    assert alone["neighbours"][0] == 0 and np.isnan(alone["nearest"][0]) and np.isnan(alone["closing"][0])


def test_predicted_path_curvature_and_agent_frame():
    pred = np.array([[[1.0, 0.0], [2.0, 0.0], [2.0, 1.0]]])  # 1 m, 1 m, then 1 m after a left turn of pi/2
    p = FF.prediction_shape(pred, np.array([0.0]), np.array([1.5]), hz=2.0)
    np.testing.assert_allclose(p["pspeed"][0], [2.0, 2.0, 2.0])
    np.testing.assert_allclose(p["pspeed_diff"][0], [0.5, 0.5, 0.5])
    assert p["pred_path"][0] == pytest.approx(3.0) and p["pred_turn"][0] == pytest.approx(math.pi / 2)
    assert p["pred_curvature"][0] == pytest.approx(math.pi / 6)  # (pi / 2) / 3 m
    assert (p["pred_lon"][0], p["pred_lat"][0], p["pred_dir"][0]) == pytest.approx((2.0, 1.0, 0.0))
    q = FF.prediction_shape(pred, np.array([math.pi / 2]), np.array([np.nan]), hz=2.0)  # heading north
    assert (q["pred_lon"][0], q["pred_lat"][0], q["pred_dir"][0]) == pytest.approx((1.0, -2.0, -math.pi / 2))
    assert np.isnan(q["pspeed_diff"]).all()
    still = FF.prediction_shape(np.zeros((1, 3, 2)), np.array([0.3]), np.array([0.0]), hz=2.0)
    assert still["pred_path"][0] == still["pred_turn"][0] == still["pred_curvature"][0] == still["pred_dir"][0] == 0


def test_gbt_matrix_columns_follow_the_names():
    pos, step, ok, present = _scene()
    pred = np.array([[[1.0, 0.0], [2.0, 0.0], [2.0, 1.0]]])
    X = FF.gbt_matrix(_track(), pos, step, ok, present, np.array([0]), pred, np.array([-1]), 2.0, 5.0)
    names = FF.feature_names(4, 3)
    assert X.shape == (1, len(names)) and names[-1] == "group" and np.isnan(X[0, -1])  # unknown group: missing
    col = dict(zip(names, X[0]))
    assert col["speed_3"] == pytest.approx(2 * math.sqrt(2)) and col["dhead_3"] == pytest.approx(math.pi / 4)
    assert col["neighbours"] == 1 and col["nearest"] == 4.0 and col["pred_path"] == pytest.approx(3.0)
    assert col["pspeed_diff_1"] == pytest.approx(2.0 - 2 * math.sqrt(2))
    X = FF.gbt_matrix(_track(), pos, step, ok, present, np.array([0]), pred, np.array([2]), 2.0, 5.0)
    assert X[0, -1] == 2


# -- floor_gbt: the stage ------------------------------------------------------------------------
def test_floor_gbt_trains_on_exactly_the_stage2_training_rows(cached_run):
    from satp.io import read_parquet_metadata
    from satp.stages.sa import source_rows

    data, run = cached_run
    store, win = CacheStore(run / "cache"), WindowStore(data / "windows")
    path = run / "diagnostics" / "floor_gbt__default.parquet"
    meta = read_parquet_metadata(path)
    fit, _ = source_rows(store, "train")
    assert meta["fit_rows"] == len(fit) == int((store.index["split"] == "train").sum())
    X = F.gbt_features(store, win)
    err = np.asarray(store.array("err"), dtype=np.float64)
    want = F.predict_floor(F.fit_gbt(X[fit], err[fit], 0), X)
    d = pl.read_parquet(path).sort("sample_id", "slot", "step")
    order = store.index.sort("sample_id", "slot")["row"].to_numpy()
    np.testing.assert_array_equal(d["est"].to_numpy().reshape(-1, want.shape[1]), want[order])
    everything = F.predict_floor(F.fit_gbt(X, err, 0), X)  # trained on every row instead: not what was written
    assert not np.array_equal(everything, want)


def test_floor_gbt_writes_complete_diagnostics(cached_run):
    from satp.io import read_parquet_metadata

    data, run = cached_run
    store = CacheStore(run / "cache")
    T = store.array("err").shape[1]
    path = run / "diagnostics" / "floor_gbt__default.parquet"
    d = pl.read_parquet(path)
    assert d.height == len(store) * T and d.select("sample_id", "slot", "step").unique().height == d.height
    assert (d["pred_method"] == "predictor").all() and (d["variant"] == "default").all()
    assert d["est"].min() >= 0 and d["est"].n_unique() > 1
    agg = d.group_by("sample_id", "slot").agg(pl.col("est").mean().alias("mean"), pl.col("est").last().alias("last"),
                                              pl.col("score_ade").first(), pl.col("score_fde").first(),
                                              pl.col("step").max())
    assert (agg["step"] == T).all()
    np.testing.assert_allclose(agg["score_ade"].to_numpy(), agg["mean"].to_numpy(), rtol=1e-12)
    np.testing.assert_allclose(agg["score_fde"].to_numpy(), agg["last"].to_numpy(), rtol=1e-12)
    meta = read_parquet_metadata(path)
    assert meta["features"] == FF.feature_names(int(WindowStore(data / "windows").meta["history"]), T)
    assert meta["gbt"] == F.GBT_STRONG_PARAMS and meta["seed"] == 0 and meta["gbt"]["loss"] == "absolute_error"


def test_floor_gbt_is_deterministic_for_a_seed(cached_run):
    data, run = cached_run
    store, win = CacheStore(run / "cache"), WindowStore(data / "windows")
    X = F.gbt_features(store, win)
    err = np.asarray(store.array("err"), dtype=np.float64)
    a, b = (F.predict_floor(F.fit_gbt(X, err, 7), X) for _ in range(2))
    np.testing.assert_array_equal(a, b)


def test_floor_gbt_is_not_refitted_when_inputs_are_unchanged(cached_run, monkeypatch):
    _, run = cached_run
    F.run_floors(run)

    def boom(*a, **k):
        raise AssertionError("refitted although the cache, windows, methods and seed are unchanged")

    monkeypatch.setattr(F, "fit_gbt", boom)
    F.run_floors(run)  # skipped: the manifest matches
    with pytest.raises(AssertionError, match="refitted"):
        F.run_floors(run, seed=1)  # a new seed is a new input


def test_floor_gbt_learns_a_full_history_signal():
    """The error grows with the speed two steps before t0, which no last-step feature shows."""
    rng = np.random.default_rng(0)
    n, n_fit, T_h, T_f = 1000, 600, 6, 6  # SAS 0.993 / 0.992 on the 400 held-out rows (3,000 / 2,000: 0.999 / 0.998)
    X = rng.normal(size=(n, len(FF.feature_names(T_h, T_f))))
    X[:, -1] = rng.integers(0, 4, n)
    err = np.abs(X[:, 2:3]) * np.arange(1, T_f + 1) / T_f + rng.uniform(0, 0.05, (n, T_f))  # speed_3
    est = F.predict_floor(F.fit_gbt(X[:n_fit], err[:n_fit]), X[n_fit:])
    assert sas(err[n_fit:].mean(1), est.mean(1)) > 0.9 and sas(err[n_fit:, -1], est[:, -1]) > 0.9


def test_trained_models_on_new_rows_are_the_runs_own(cached_run):
    """satp assess's path: the fitted floors' models handed to floor_estimates give the run's diagnostics."""
    data, run = cached_run
    store, win = CacheStore(run / "cache"), WindowStore(data / "windows")
    models = {m: F.fitted_models(m, store, F.floor_matrix(m, store, win), 0)[0] for m in F.FITTED}
    est, n_fit = F.floor_estimates(F.FLOORS, store, win, models)
    assert n_fit == {"floor_fitted": 0, "floor_gbt": 0}  # nothing fitted again
    order = store.index.sort("sample_id", "slot")["row"].to_numpy()
    for m in F.FLOORS:
        d = pl.read_parquet(run / "diagnostics" / f"{m}__default.parquet").sort("sample_id", "slot", "step")
        np.testing.assert_array_equal(d["est"].to_numpy().reshape(len(order), -1), est[m][order])

"""The key acceptance test: replaying a raw record through ``.step`` gives the batch pipeline's numbers.

For every window of the record (t0 = its last history frame), the step that
closes t0 must report each target agent of the window with the trajectory of
``predictions/<pred_method>__default.parquet`` and the estimate of
``diagnostics/<method>__<variant>.parquet`` to 1e-5 m, and build the same model
inputs as ``DATA_DIR/windows`` (features, positions, slots, origin).
"""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from satp.contracts.window_store import WindowStore
from satp.online import SelfAwarePredictor
from satp.online.replay import raw_frames, read_raw_record

#: the batch pipeline's cache stage and the online API both run the frozen predictor through its inference
#: plan (satp.models.fast), so their trajectories are one function (an eager float32 path is 1.4e-5 m from
#: the float64 function on an AVX-512 CPU, the plan 4.6e-6 m: tests/models/test_fast.py)
TOL = 1e-5


def _raw(smoke_out, dataset: str):
    if dataset == "sind":
        return smoke_out / "raw" / "sind" / "Synthetic" / "syn_4"
    return smoke_out / "raw" / "interaction" / "recorded_trackfiles" / "SYN_Intersection_VA" / "vehicle_tracks_000.csv"


def _stream(p: SelfAwarePredictor, tracks: pl.DataFrame) -> tuple[dict, dict]:
    """{t0 (rounded): StepResult}, {t0: Window} of the steps that reported agents."""
    res, win = {}, {}
    for fr in raw_frames(tracks):
        r = p.step(fr)
        if r.n:
            res[round(r.t0, 6)] = r
            win[round(r.t0, 6)] = p.last_window
    return res, win


def _offline(run, data, record: str, method: str, variant: str, pred_method: str) -> pl.DataFrame:
    pred = pl.read_parquet(run / "predictions" / f"{pred_method}__default.parquet").filter(pl.col("record") == record)
    smp = pl.read_parquet(data / "windows" / "samples.parquet").select("sample_id", "t0")
    out = pred.join(smp, on="sample_id")
    if method != "predictor":
        diag = pl.read_parquet(run / "diagnostics" / f"{method}__{variant}.parquet").select(
            "sample_id", "slot", "step", "est")
        out = out.join(diag, on=["sample_id", "slot", "step"])
    return out.sort("sample_id", "slot", "step")


def _compare(res: dict, off: pl.DataFrame, has_est: bool) -> int:
    """Assert equality for every (window, target agent) of ``off``; returns the number compared."""
    T = int(off["step"].max())
    agents = off.group_by(["sample_id", "slot"], maintain_order=True).agg(
        pl.col("t0").first(), pl.col("track_id").first(), pl.col("pred_x"), pl.col("pred_y"),
        *([pl.col("est")] if has_est else []))
    n = 0
    for a in agents.iter_rows(named=True):
        r = res.get(round(a["t0"], 6))
        assert r is not None, f"no online prediction at t0 = {a['t0']}"
        i = np.flatnonzero(r.track_id == a["track_id"])
        assert len(i) == 1, f"track {a['track_id']} not reported at t0 = {a['t0']}"
        i = int(i[0])
        assert r.slot[i] == a["slot"]
        want = np.stack([a["pred_x"], a["pred_y"]], axis=1)
        assert r.pred.shape[1:] == (T, 2)
        np.testing.assert_allclose(r.pred[i], want, rtol=0, atol=TOL)
        if has_est:
            np.testing.assert_allclose(r.est[i], np.asarray(a["est"]), rtol=0, atol=TOL)
        n += 1
    return n


@pytest.mark.parametrize("dataset", ["sind", "interaction"])
def test_sa_stream_equals_batch_pipeline(smoke_out, smoke_run, dataset):
    ds, record, tracks = read_raw_record(_raw(smoke_out, dataset))
    assert ds == dataset
    p = SelfAwarePredictor.from_run(smoke_run, method="sa", device="cpu", dataset=dataset)
    res, win = _stream(p, tracks)
    off = _offline(smoke_run, smoke_out / "data", record, "sa", "concat-lstm-distance", "predictor")
    assert off.height > 0
    assert _compare(res, off, True) == off.select("sample_id", "slot").unique().height

    # the model inputs equal the windows builder's, for every window of the record
    store = WindowStore(smoke_out / "data" / "windows")
    smp = store.samples.filter(pl.col("record") == record)
    for sid, t0 in smp.select("sample_id", "t0").iter_rows():
        w = win[round(t0, 6)]
        for k in ("features", "hist_xy", "present", "origin", "group"):
            want = np.asarray(store.array(k)[sid])
            np.testing.assert_allclose(w.arrays[k][0], want, rtol=0, atol=1e-9, err_msg=f"{k} at t0 = {t0}")
        idx = store.index.filter(pl.col("sample_id") == sid).sort("slot")
        assert list(w.ids[idx["slot"].to_numpy()]) == idx["track_id"].to_list()


@pytest.mark.parametrize("method,pred_method", [("predictor", "predictor"), ("mu_entropy", "mu"), ("ae", "predictor"),
                                                ("ensemble", "ensemble")])
def test_baseline_stream_equals_batch_pipeline(smoke_out, smoke_run, method, pred_method):
    ds, record, tracks = read_raw_record(_raw(smoke_out, "sind"))
    p = SelfAwarePredictor.from_run(smoke_run, method=method, device="cpu", dataset=ds)
    res, _ = _stream(p, tracks.filter(pl.col("t") < 20.0))
    off = _offline(smoke_run, smoke_out / "data", record, method, "default", pred_method).filter(pl.col("t0") < 19.0)
    assert off.height > 0
    assert _compare(res, off, method != "predictor") > 0


def test_conformal_radius_and_alarm_match_calibrate(smoke_out, smoke_run):
    """r(t) = Q * max(est, eps) equals RUN_DIR/bounds.parquet (joint, alpha 0.1) for the same test rows."""
    ds, record, tracks = read_raw_record(_raw(smoke_out, "sind"))
    p = SelfAwarePredictor.from_run(smoke_run, method="sa", device="cpu", dataset=ds, alpha=0.1)
    cal = p.calibration
    assert cal is not None and not cal.shift and np.isfinite(cal.q) and np.isfinite(cal.threshold)
    res, _ = _stream(p, tracks)
    b = pl.read_parquet(smoke_run / "bounds.parquet").filter(
        (pl.col("method") == "sa") & (pl.col("variant") == "concat-lstm-distance") & (pl.col("mode") == "joint")
        & (pl.col("alpha") == 0.1))
    idx = pl.read_parquet(smoke_out / "data" / "windows" / "index.parquet").select("sample_id", "slot", "track_id", "t0")
    b = b.join(idx, on=["sample_id", "slot"]).filter(pl.col("sample_id").is_in(
        pl.read_parquet(smoke_out / "data" / "windows" / "samples.parquet").filter(
            pl.col("record") == record)["sample_id"].implode())).sort("sample_id", "slot", "step")
    assert b.height > 0
    for (sid, slot), g in b.group_by(["sample_id", "slot"], maintain_order=True):
        r = res[round(g["t0"][0], 6)]
        i = int(np.flatnonzero(r.track_id == g["track_id"][0])[0])
        np.testing.assert_allclose(r.radius[i], g["radius"].to_numpy(), rtol=1e-6, atol=1e-5)
        assert r.alarm[i] == (r.est[i, -1] >= cal.threshold)


def test_the_inference_plan_is_within_1e5_m_of_the_float64_predictor(smoke_out, smoke_run):
    """The plan (online path) against the trained predictor evaluated in float64, on every predicting frame."""
    import copy

    import torch

    from satp.engine.frozen import load_predictor
    from satp.engine.runners import inference_plan, predict_planned

    ds, _, tracks = read_raw_record(_raw(smoke_out, "sind"))
    p = SelfAwarePredictor.from_run(smoke_run, method="predictor", device="cpu", dataset=ds)
    adapter, _ = load_predictor(smoke_run, "cpu")
    plan = inference_plan(adapter)
    m64 = copy.deepcopy(adapter.model).double()
    err_plan = err_eager = 0.0
    frames = 0
    with torch.inference_mode():
        for fr in raw_frames(tracks):
            if not p.step(fr).n:
                continue
            b = p.last_batch
            x, A, present = adapter.inputs(b)
            exact = m64(x.double(), A.double(), present)[0].cumsum(1)
            err_plan = max(err_plan, float((predict_planned(adapter, plan, b, "present").pred_rel - exact).abs().max()))
            err_eager = max(err_eager, float((adapter.predict(b, "present").pred_rel - exact).abs().max()))
            frames += 1
    assert frames > 50
    # measured: plan 4.6e-6 m, eager float32 1.4e-5 m on an AVX-512 Intel CPU; 5.1e-6 and 4.9e-6 m
    # on an AVX2 AMD EPYC (the kernels round differently). Only the bound against float64 is asserted:
    # one float32 path's rounding against another's differs from CPU to CPU
    print(f"max error vs float64 over {frames} frames: plan {err_plan:.2e} m, eager {err_eager:.2e} m")
    assert err_plan < 1e-5


def test_mondrian_radius_matches_calibrate(smoke_out, smoke_run):
    """mondrian=True: one q per agent group; the tube over the test record's agents has calibrate's
    Mondrian mean finite radius and share of infinite cells (a group without calib rows: infinite)."""
    ds, record, tracks = read_raw_record(_raw(smoke_out, "sind"))
    p = SelfAwarePredictor.from_run(smoke_run, method="sa", device="cpu", dataset=ds, alpha=0.1, mondrian=True)
    assert p.calibration.q_group and set(p.calibration.q_group) <= {"pedestrian", "two_wheeler", "small_vehicle",
                                                                     "big_vehicle", "unknown"}
    res, _ = _stream(p, tracks)
    off = _offline(smoke_run, smoke_out / "data", record, "sa", "concat-lstm-distance", "predictor")
    agents = off.group_by(["sample_id", "slot"], maintain_order=True).agg(pl.col("t0", "track_id").first())
    radii = []
    for a in agents.iter_rows(named=True):
        r = res[round(a["t0"], 6)]
        i = int(np.flatnonzero(r.track_id == a["track_id"])[0])
        q = p.calibration.q_group.get(r.agent_group[i], np.inf)
        np.testing.assert_allclose(r.radius[i], q * np.maximum(r.est[i], p.calibration.eps), rtol=1e-12)
        radii.append(r.radius[i])
    radii = np.concatenate(radii)
    row = pl.read_parquet(smoke_run / "coverage.parquet").filter(
        (pl.col("method") == "sa") & (pl.col("variant") == "concat-lstm-distance") & (pl.col("dataset") == ds)
        & (pl.col("alpha") == 0.1) & (pl.col("mode") == "joint") & (pl.col("calibration") == "mondrian")
        & (pl.col("agent_group") == "all")).row(0, named=True)
    fin = np.isfinite(radii)
    assert 1.0 - fin.mean() == pytest.approx(row["inf_fraction"], abs=1e-12)
    assert radii[fin].mean() == pytest.approx(row["mean_finite_radius"], rel=1e-5)

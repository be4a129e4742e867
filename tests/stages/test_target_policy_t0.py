"""``target_policy = "t0"``: an unobserved future step never counts as an error.

Windows built under ``t0`` hold targets whose future is cut short (``fut_mask``
False at some steps, ``fut_xy`` 0 there). The mask has to survive windows ->
cache -> predictions -> metrics: the cache stores it (``fut_mask.npy``, err and
gt NaN where unobserved), the predictions table has null err there, the metrics
(ADE, FDE, per-step, SAS) use only the observed steps, and stage 2 and the
fitted floors never train on them. The reference is a numpy loop over the raw
window arrays; the invariance check rewrites the unobserved future positions to
garbage and wants every output unchanged.
"""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
import torch

from satp.contracts.cache_store import CacheStore
from satp.contracts.outputs import write_diagnostics
from satp.contracts.window_store import WindowStore
from satp.eval import metrics as M
from satp.eval.evaluate import compute_metrics, load_joined
from satp.models.cv import ConstantVelocity
from satp.stages import floors as F
from satp.stages.cache import cache_predictor
from satp.stages.sa import gather_rows, summarise
from tests._dummies import make_windows

T_F = 6


def _garbage(src, dst):
    """A copy of the windows at ``src`` whose unobserved future positions hold 1e4 m instead of 0."""
    import shutil

    shutil.copytree(src, dst)
    fut = np.load(dst / "fut_xy.npy")
    mask = np.load(dst / "fut_mask.npy")  # (S, T_f, V)
    fut[np.broadcast_to(~mask[:, None], fut.shape)] = 1.0e4
    np.save(dst / "fut_xy.npy", fut)
    return dst


def _run(tmp, windows, name):
    run = tmp / name
    cache_predictor(ConstantVelocity(T_F), windows, run / "cache", run, "cv", "default", quiet=True)
    store = CacheStore(run / "cache")
    idx = store.index.sort("row")
    est = np.random.default_rng(3).uniform(0, 5, (idx.height, T_F))  # any score: what counts is the error side
    write_diagnostics(run, "sa", "concat-lstm-distance", "cv", "default", idx, est, est.mean(1), est[:, -1])
    return run, store, est


@pytest.fixture(scope="module")
def t0(tmp_path_factory):
    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("t0")
    w = make_windows(tmp / "w", n_samples=12, V=6, seed=7, target_policy="t0")
    run, store, est = _run(tmp, w, "run")
    win = WindowStore(w)
    s, v = np.nonzero(np.asarray(win.array("target")))
    fut, last = np.asarray(win.array("fut_xy"))[s, :, :, v], np.asarray(win.array("hist_xy"))[s, :, -1, v]
    disp = np.asarray(win.array("features"))[s, :2, -1, v].astype(np.float64)
    seen = np.asarray(win.array("fut_mask"))[s, :, v].astype(bool)  # (M, T_f)
    err = np.full(seen.shape, np.nan)
    for n in range(len(s)):  # reference: constant velocity, one agent and step at a time, observed steps only
        for k in range(T_F):
            if seen[n, k]:
                err[n, k] = np.hypot(*(last[n] + disp[n] * (k + 1) - fut[n, :, k]))
    return {"tmp": tmp, "w": w, "run": run, "store": store, "est": est, "seen": seen, "err": err}


def test_fixture_has_cut_futures(t0):
    seen = t0["seen"]
    assert (~seen).sum() >= 5 and (~seen[:, -1]).sum() >= 2 and seen.any(1).all()


def test_cache_keeps_the_future_mask(t0):
    store, seen = t0["store"], t0["seen"]
    np.testing.assert_array_equal(store.fut_mask(), seen)
    err = np.asarray(store.array("err"), dtype=np.float64)
    assert np.array_equal(np.isnan(err), ~seen) and np.isnan(np.asarray(store.array("gt"))[~seen]).all()
    np.testing.assert_allclose(err[seen], t0["err"][seen], atol=1e-4)


def test_predictions_have_no_error_at_unobserved_steps(t0):
    p = pl.read_parquet(t0["run"] / "predictions" / "cv__default.parquet").sort("sample_id", "slot", "step")
    seen, ref = t0["seen"], t0["err"]
    err = p["err"].to_numpy().reshape(-1, T_F)
    assert np.array_equal(p["err"].is_null().to_numpy().reshape(-1, T_F), ~seen)
    np.testing.assert_allclose(err[seen], ref[seen], atol=1e-5)  # the predictor's float32 positions
    ade = p.filter(pl.col("step") == 1)["ade"].to_numpy()
    np.testing.assert_allclose(ade, [err[n][seen[n]].mean() for n in range(len(err))], rtol=1e-12)
    fde = p.filter(pl.col("step") == 1)["fde"]
    assert np.array_equal(fde.is_null().to_numpy(), ~seen[:, -1])
    assert p["gt_x"].is_null().sum() == (~seen).sum()


def test_metrics_and_sas_use_only_observed_steps(t0):
    met = compute_metrics(load_joined(t0["run"]), n_boot=0)
    idx = t0["store"].index.sort("row")
    test = (idx["split"] == "test").to_numpy()
    p = pl.read_parquet(t0["run"] / "predictions" / "cv__default.parquet").sort("sample_id", "slot", "step")
    err = p["err"].fill_null(1e9).to_numpy().reshape(-1, T_F)  # a null that counted would show as 1e9 m
    seen, ref, est = t0["seen"][test], err[test], t0["est"][test]
    ade = np.array([ref[n][seen[n]].mean() for n in range(len(ref))])
    last = seen[:, -1]

    def row(kind):
        return met.filter((pl.col("error_kind") == kind) & (pl.col("agent_group") == "all")).row(0, named=True)

    assert row("ade")["n"] == len(ade) and row("ade")["sas"] == pytest.approx(M.sas(ade, est.mean(1)), rel=1e-12)
    assert row("ade")["mean_error"] == pytest.approx(ade.mean(), rel=1e-12)
    assert row("fde")["n"] == last.sum() < len(ade)
    assert row("fde")["sas"] == pytest.approx(M.sas(ref[last, -1], est[last, -1]), rel=1e-12)
    for k in range(T_F):
        r = row(f"step{k + 1}")
        assert r["n"] == seen[:, k].sum()
        assert r["mean_error"] == pytest.approx(ref[seen[:, k], k].mean(), rel=1e-12)


def test_garbage_at_unobserved_steps_changes_nothing(t0):
    """The unobserved future positions rewritten to 1e4 m: cache, predictions and metrics unchanged."""
    w2 = _garbage(t0["w"], t0["tmp"] / "w_garbage")
    run2, store2, _ = _run(t0["tmp"], w2, "run_garbage")
    a, b = t0["store"], store2
    for k in ("err", "gt", "pred"):
        np.testing.assert_array_equal(np.asarray(a.array(k)), np.asarray(b.array(k)))
    pa = pl.read_parquet(t0["run"] / "predictions" / "cv__default.parquet").drop("gt_x", "gt_y")
    pb = pl.read_parquet(run2 / "predictions" / "cv__default.parquet").drop("gt_x", "gt_y")
    assert pa.equals(pb)
    ma, mb = (compute_metrics(load_joined(r), n_boot=0) for r in (t0["run"], run2))
    assert ma.equals(mb)


def test_stage2_rows_mask_unobserved_steps(t0):
    store, seen = t0["store"], t0["seen"]
    rows = np.arange(len(store))
    b = gather_rows(store, rows, "distance")
    assert torch.isfinite(b["label"]).all() and np.array_equal(b["mask"].numpy(), seen)
    assert (b["label"][..., 0].numpy()[~seen] == 0).all()
    v = gather_rows(store, rows, "velocity")
    want = seen & np.concatenate([np.ones((len(seen), 1), bool), seen[:, :-1]], 1)
    assert torch.isfinite(v["label"]).all() and np.array_equal(v["mask"].numpy(), want)
    s = summarise(t0["est"], np.asarray(store.array("err"), dtype=np.float64), store.index.sort("row")["split"].to_numpy())
    assert all(np.isfinite(r["err_step_mean"]).all() and np.isfinite(r["sas_ade"]) for r in s.values())


def test_fitted_floor_skips_unobserved_steps(t0):
    err = np.asarray(t0["store"].array("err"), dtype=np.float64)
    X = np.random.default_rng(0).normal(size=(len(err), len(F.FEATURES)))
    X[:, F.FEATURES.index("group")] = 0
    models = F.fit_floor(X, err)
    assert [m.n_features_in_ for m in models] == [len(F.FEATURES)] * T_F
    assert np.isfinite(F.predict_floor(models, X)).all()


def test_calibrate_refuses_cut_futures_instead_of_counting_them(t0):
    from satp.eval.calibrate import _cells, load_rows

    rows = load_rows(t0["run"], ("train", "val", "test"))
    assert rows.filter(pl.col("err").is_null()).height > 0  # the unobserved steps, not "missing trajectories"
    with pytest.raises(ValueError, match="unobserved future steps .*target_policy t0"):
        _cells(rows)

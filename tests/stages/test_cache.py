"""Stage-1 cache: equals a fresh forward pass, world-metre predictions, byte-identical reruns, CLI."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
import torch
from typer.testing import CliRunner

import satp.engine.frozen as F
import satp.engine.batches as B
import satp.stages.predictor as P
from satp.stages.cache import build_cache, cache_predictor
from satp.contracts.cache_store import CACHE_ARRAYS, CacheDataset, CacheStore
from satp.cli import app
from satp.io import read_parquet_metadata
from satp.models.cv import ConstantVelocity
from satp.contracts.window_store import WindowStore
from tests._dummies import make_windows

torch.set_num_threads(1)
V = 10


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache")
    make_windows(root / "data" / "windows", n_samples=18, V=V, seed=5)
    P.train_predictor(root / "data", root / "run", epochs=1, batch_size=6, device="cpu", quiet=True)
    res = build_cache(root / "run", device="cpu", batch_size=4, quiet=True)
    return root, res


def _targets(store):
    t = np.asarray(store.array("target"))
    s, v = np.nonzero(t)
    return s, v


def test_cache_equals_fresh_forward_pass(run):
    root, res = run
    store = WindowStore(root / "data" / "windows")
    cache = CacheStore(root / "run" / "cache")
    s, v = _targets(store)
    idx = cache.index
    assert idx["sample_id"].to_list() == s.tolist() and idx["slot"].to_list() == v.tolist()
    assert idx["row"].to_list() == list(range(len(s))) == list(range(res["predictor"]["rows"]))
    model, _ = F.load_predictor(root / "run", device="cpu")
    batch = B.gather_batch(store, np.arange(len(store)))  # one batch: other batching than the cache
    with torch.no_grad():
        out = model.predict(batch, "target")
    np.testing.assert_allclose(cache.array("pred"), out.pred_rel.numpy(), rtol=0, atol=1e-5)
    # the cache runs the frozen predictor's inference plan (BatchNorm folded, aggregation first): the eager
    # modules' function to float rounding, relative for features of magnitude ~10 (measured 1.4e-6)
    np.testing.assert_allclose(cache.array("graph_features"), out.feature.numpy(), rtol=1e-5, atol=1e-5)
    assert cache.array("graph_features").dtype == np.float32 and cache.array("graph_features").shape[1:] == (6, 64)
    last = np.asarray(store.array("hist_xy"))[s, :, -1, v]  # (M, 2)
    gt = np.asarray(store.array("fut_xy"))[s, :, :, v].transpose(0, 2, 1) - last[:, None]
    np.testing.assert_allclose(cache.array("gt"), gt, rtol=0, atol=1e-5)
    hist = np.asarray(store.array("hist_xy"))[s, :, :, v].transpose(0, 2, 1) - last[:, None]
    np.testing.assert_allclose(cache.array("hist"), hist, rtol=0, atol=1e-5)
    # float32 values of up to ~20 m: one ulp is 1.9e-6 m there, so the bound is relative (a few ulps)
    np.testing.assert_allclose(cache.array("err"), np.linalg.norm(cache.array("pred") - cache.array("gt"), axis=-1),
                               rtol=5e-7, atol=1e-6)
    row = CacheDataset(cache, split="test")[0]
    assert row["graph_features"].shape == (6, 64) and row["pred"].shape == (6, 2)


def test_predictions_are_world_metres(run):
    root, _ = run
    store = WindowStore(root / "data" / "windows")
    cache = CacheStore(root / "run" / "cache")
    s, v = _targets(store)
    origin = np.asarray(store.array("origin"))[s]
    last = np.asarray(store.array("hist_xy"))[s, :, -1, v]
    fut = np.asarray(store.array("fut_xy"))[s, :, :, v].transpose(0, 2, 1)
    df = pl.read_parquet(root / "run" / "predictions" / "predictor__default.parquet")
    assert df.height == 6 * len(s) and set(df["method"]) == {"predictor"}
    assert df["step"].to_list()[:6] == [1, 2, 3, 4, 5, 6]
    pred = df.select("pred_x", "pred_y").to_numpy().reshape(-1, 6, 2)
    gtw = df.select("gt_x", "gt_y").to_numpy().reshape(-1, 6, 2)
    np.testing.assert_array_equal(gtw, origin[:, None] + fut)
    np.testing.assert_allclose(pred, origin[:, None] + last[:, None] + cache.array("pred"), rtol=0, atol=1e-9)
    err = np.linalg.norm(pred - gtw, axis=-1)
    np.testing.assert_allclose(df["err"].to_numpy(), err.ravel(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(df["ade"].to_numpy()[::6], err.mean(1), rtol=0, atol=1e-12)
    meta = read_parquet_metadata(root / "run" / "predictions" / "predictor__default.parquet")
    assert meta["predictor_checkpoint_hash"] == CacheStore(root / "run" / "cache").meta["predictor_checkpoint_hash"]
    # constant velocity: last observed displacement extrapolated
    cv = pl.read_parquet(root / "run" / "predictions" / "cv__default.parquet")
    d = np.asarray(store.array("features"))[s, :2, -1, v].astype(np.float64)
    want = origin[:, None] + last[:, None] + d[:, None] * np.arange(1, 7)[None, :, None]
    np.testing.assert_allclose(cv.select("pred_x", "pred_y").to_numpy().reshape(-1, 6, 2), want, rtol=0, atol=1e-5)
    assert cv["track_id"].to_list() == df["track_id"].to_list()


def _files(root):
    c = root / "run" / "cache"
    names = [c / f"{k}.npy" for k in CACHE_ARRAYS] + [c / "index.parquet", c / "meta.json"]
    names += [root / "run" / "predictions" / f"{m}__default.parquet" for m in ("predictor", "cv")]
    return {p.name: p.read_bytes() for p in names}


def test_caching_twice_is_byte_identical_and_skips(run):
    root, first = run
    before = _files(root)
    again = build_cache(root / "run", device="cpu", batch_size=4, quiet=True)
    assert again["skipped"] and again["predictor"]["metrics"] == first["predictor"]["metrics"]
    forced = build_cache(root / "run", device="cpu", batch_size=4, quiet=True, force=True)
    assert not forced["skipped"]
    assert _files(root) == before


def test_cache_predictor_is_generic(run, tmp_path):
    root, _ = run
    res = cache_predictor(ConstantVelocity(6), root / "data" / "windows", tmp_path / "cvcache", None, "cv",
                          quiet=True)
    c = CacheStore(tmp_path / "cvcache")
    assert c.meta["feature_dim"] == 0 and c.array("graph_features").shape == (res["rows"], 6, 0)
    cv = pl.read_parquet(root / "run" / "predictions" / "cv__default.parquet")
    np.testing.assert_allclose(c.array("err").ravel(), cv["err"].to_numpy(), rtol=0, atol=1e-4)
    assert res["predictions"] is None


def test_cli_cache_and_train(run, tmp_path):
    root, _ = run
    r = CliRunner().invoke(app, ["cache", str(root / "run"), "--device", "cpu", "--batch-size", "4"])
    assert r.exit_code == 0, r.output
    assert '"skipped": true' in r.output
    r = CliRunner().invoke(app, ["train", "predictor", str(root / "data"), "--run", str(tmp_path / "r"),
                                 "--epochs", "1", "--batch-size", "6", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "r" / "predictor" / "best.pt").exists()

"""The hybrid SA variant (``residual = "floor_gbt"``, ``-resid-gbt``, issue 29): floor_gbt's estimate plus a
learned correction. Its training rows' floor estimates are cross-fitted by record (no row's estimate from a
model that saw its record); every other row's are floor_gbt's own; the variant trains and scores end to end."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
import torch

from satp.contracts.cache_store import CacheStore
from satp.contracts.methods import is_hybrid, parse_variant, variant_name
from satp.contracts.window_store import WindowStore
from satp.models.sa import SAConfig, SAModule
from satp.stages import floors as F
from satp.stages.cache import build_cache
from satp.stages.predictor import train_predictor
from satp.stages.sa import hybrid_floor, source_rows, train_sa
from tests._dummies import make_windows

FULL_KW = {"fusion": "full", "estimator": "mlp", "frame": "agent", "kinematics": True}
HYBRID = {**FULL_KW, "residual": "floor_gbt"}


# -- names ---------------------------------------------------------------------------------------------
def test_hybrid_names_round_trip_and_refusals():
    assert variant_name(**HYBRID) == "full-mlp-distance-agent-kin-resid-gbt"
    assert variant_name(**HYBRID, graph=False) == "full-mlp-distance-agent-kin-nograph-resid-gbt"
    p = parse_variant("full-mlp-distance-agent-kin-nograph-resid-gbt-seed2")
    assert (p["residual"], p["graph"], p["seed"], p["fusion"]) == ("floor_gbt", False, 2, "full")
    assert parse_variant("full-mlp-distance-agent-kin")["residual"] is None
    assert is_hybrid("full-mlp-distance-agent-kin-resid-gbt-seed1")
    assert not any(is_hybrid(v) for v in ("full-mlp-distance-agent-kin", "concat-lstm-distance", "default", "seed1"))
    with pytest.raises(ValueError, match="needs fusion 'full'"):
        variant_name(residual="floor_gbt")
    with pytest.raises(ValueError, match="expected one of"):
        variant_name(**FULL_KW, residual="floor_speed")
    with pytest.raises(ValueError, match="needs fusion 'full'"):
        SAConfig(residual="floor_gbt")
    assert "residual" not in SAConfig(**FULL_KW).to_dict()  # unchanged configs of the other variants
    assert SAConfig(**HYBRID).to_dict()["residual"] == "floor_gbt"


# -- the module ----------------------------------------------------------------------------------------
def _inputs(n=7, seed=0):
    g = torch.Generator().manual_seed(seed)
    hist = torch.cumsum(torch.rand(n, 6, 2, generator=g), 1)
    hist = hist - hist[:, -1:]
    return (torch.randn(n, 6, 64, generator=g), torch.cumsum(torch.rand(n, 6, 2, generator=g), 1), hist,
            torch.rand(n, 6, generator=g) * 3)


def test_untrained_hybrid_is_its_floor_exactly_and_needs_it():
    feat, pred, hist, floor = _inputs()
    m = SAModule(SAConfig(**HYBRID))
    assert m.cfg.full_dim == SAConfig(**FULL_KW).full_dim + 6  # the floor's 6 per-step estimates are inputs
    with torch.no_grad():
        out = m(feat, pred, hist, floor)
    assert out.shape == (7, 6, 1)
    assert torch.equal(out[..., 0], floor)  # zero correction at initialisation
    with pytest.raises(ValueError, match="needs the floor's estimate"):
        m(feat, pred, hist)


def test_hybrid_correction_depends_on_the_floor_input():
    feat, pred, hist, floor = _inputs()
    torch.manual_seed(0)
    m = SAModule(SAConfig(**HYBRID))
    torch.nn.init.normal_(m.decoder.weight, std=0.1)
    with torch.no_grad():
        a, b = m(feat, pred, hist, floor)[..., 0], m(feat, pred, hist, floor + 1.0)[..., 0]
    corr_a, corr_b = a - floor, b - (floor + 1.0)
    assert not torch.allclose(corr_a, corr_b)  # the floor's estimate is an input of the correction too


# -- cross-fitting by record ---------------------------------------------------------------------------
def test_record_folds_keep_records_whole():
    groups = np.array(["a"] * 5 + ["b"] * 3 + ["c"] * 4 + ["d"] * 1 + ["e"] * 2 + ["f"] * 2)
    fold = F.record_folds(groups, 5)
    assert set(fold.tolist()) == set(range(5))
    for g in np.unique(groups):
        assert len(set(fold[groups == g].tolist())) == 1
    assert set(F.record_folds(groups[:8], 5).tolist()) == {0, 1}  # two records: two folds
    with pytest.raises(ValueError, match=">= 2 training records, found 1"):
        F.record_folds(np.array(["a", "a"]))


@pytest.fixture(scope="module")
def run3(tmp_path_factory):
    """A tiny run whose training split spans three records (rec0..rec2), with its floors and the hybrid's
    floor_gbt estimates (``hybrid_floor``), computed once for the module with every ``fit_gbt`` call and
    ``gbt_hybrid_inputs``' result recorded -> (data, run, {"fits": [(X, err, seed, models)], "got", "est"})."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("hybrid")
    make_windows(root / "data" / "windows", n_samples=24, V=8, seed=3, splits=("train", "train", "val", "test"))
    run = root / "run"
    train_predictor(root / "data", run, epochs=1, batch_size=4, device="cpu", quiet=True)
    build_cache(run, device="cpu", quiet=True)
    F.run_floors(run, methods=["floor_gbt"])
    seen = {"fits": [], "got": []}
    real_fit, real_inputs = F.fit_gbt, F.gbt_hybrid_inputs

    def fit_spy(Xf, err, seed=0):
        models = real_fit(Xf, err, seed)
        seen["fits"].append((Xf.copy(), err.copy(), seed, models))
        return models

    def inputs_spy(*a, **k):
        got = real_inputs(*a, **k)
        seen["got"].append(got)
        return got

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(F, "fit_gbt", fit_spy)
        mp.setattr(F, "gbt_hybrid_inputs", inputs_spy)
        seen["est"] = hybrid_floor(run, CacheStore(run / "cache"), seed=0)
    assert len(seen["got"]) == 1  # computed here, not read back
    seen["got"] = seen["got"][0]
    return root / "data", run, seen


def _row_keys(X: np.ndarray) -> list[bytes]:
    return [r.tobytes() for r in np.nan_to_num(X, nan=-1e300)]


def test_no_training_row_gets_an_estimate_from_a_model_that_saw_its_record(run3):
    data, run, seen = run3
    store, win = CacheStore(run / "cache"), WindowStore(data / "windows")
    X = F.gbt_features(store, win)
    keys = _row_keys(X)
    assert len(set(keys)) == len(keys)  # every row's features are distinct: a fitted matrix names its rows
    row_of = {k: i for i, k in enumerate(keys)}
    record = store.index.sort("row")["record"].to_numpy()
    err = np.asarray(store.array("err"), dtype=np.float64)
    got = seen["got"]
    fits = [[row_of[k] for k in _row_keys(Xf)] for Xf, *_ in seen["fits"]]  # each fit's rows, in its order
    fit_rows, _ = source_rows(store, "train")
    assert np.array_equal(got["fit_rows"], fit_rows)
    assert np.array_equal(seen["est"], got["est"])  # hybrid_floor hands back gbt_hybrid_inputs' estimate
    assert set(np.unique(record[fit_rows]).tolist()) == {"rec0", "rec1", "rec2"}
    assert (got["fold"][fit_rows] >= 0).all() and (np.delete(got["fold"], fit_rows) == -1).all()
    assert len(set(got["fold"][fit_rows].tolist())) == 3  # min(5 folds, 3 records)
    assert set(fits[0]) == set(fit_rows.tolist())  # the first fit: floor_gbt on all training rows
    assert len(fits) == 1 + 3
    for rows, (_, err_f, seed, _) in zip(fits, seen["fits"]):
        np.testing.assert_array_equal(err_f, err[rows])  # each fit's targets are its own rows' errors
        assert seed == 0
    for f, rows, (_, _, _, models) in zip(range(3), fits[1:], seen["fits"][1:]):
        held = fit_rows[got["fold"][fit_rows] == f]
        assert set(rows) == set(fit_rows.tolist()) - set(held.tolist())  # every training row of the other folds
        assert not set(record[rows].tolist()) & set(record[held].tolist())  # none of the held records
        assert rows == sorted(rows)
        # the held rows' estimates are exactly that model's (fit_gbt, floor_gbt's settings, on those rows)
        np.testing.assert_array_equal(got["est"][held], F.predict_floor(models, X[held]))


def test_other_rows_get_floor_gbts_own_estimate_and_the_oof_differs(run3, monkeypatch):
    data, run, seen = run3
    store = CacheStore(run / "cache")
    est = seen["est"]
    diag = pl.read_parquet(run / "diagnostics" / "floor_gbt__default.parquet").sort("sample_id", "slot", "step")
    idx = store.index.sort("row")
    fit_rows, _ = source_rows(store, "train")
    rows = np.setdiff1d(np.arange(len(idx)), fit_rows)
    want = (idx.with_row_index("r").join(diag, on=["sample_id", "slot"]).sort("r", "step")
            ["est"].to_numpy().reshape(len(idx), -1))
    np.testing.assert_array_equal(est[rows], want[rows])  # the same model on the same features
    assert not np.allclose(est[fit_rows], want[fit_rows])  # in-sample estimates are not what the hybrid reads

    def boom(*a, **k):
        raise AssertionError("refitted although the cache, windows, settings and seed are unchanged")

    monkeypatch.setattr(F, "fit_gbt", boom)
    assert np.array_equal(hybrid_floor(run, store, seed=0), est)  # kept: read back, not refitted
    assert (run / "sa" / ".floor_gbt" / "manifest.json").exists()


# -- end to end ----------------------------------------------------------------------------------------
def test_hybrid_trains_and_scores_end_to_end(run3, tmp_path):
    """On a copy of the tiny three-record run (its floor_gbt estimates for the hybrid already kept by
    ``hybrid_floor``, so nothing is cross-fitted again): train, diagnostics, evaluate, skip, refusals."""
    import shutil

    from satp.eval.evaluate import evaluate

    data, src, _ = run3
    shutil.copytree(data.parent, tmp_path / "root", symlinks=True)
    run = tmp_path / "root" / src.name
    res = train_sa(run, **HYBRID, epochs=2, batch_size=256, device="cpu", quiet=True)
    v = "full-mlp-distance-agent-kin-resid-gbt"
    assert res["variant"] == v and not res["skipped"]
    d = pl.read_parquet(run / "diagnostics" / f"sa__{v}.parquet")
    assert d["est"].is_finite().all() and (d["est"] >= 0).all()
    evaluate(run)
    m = pl.read_parquet(run / "metrics.parquet").filter(
        (pl.col("method") == "sa") & (pl.col("variant") == v) & (pl.col("split") == "test")
        & (pl.col("agent_group") == "all") & pl.col("error_kind").is_in(["ade", "fde"]))
    assert m.height > 0 and m["sas"].is_finite().all()
    again = train_sa(run, **HYBRID, epochs=2, batch_size=256, device="cpu", quiet=True)
    assert again["skipped"]  # the floor estimates are read back: the manifest matches
    from satp.engine.runners import sa_runner
    from satp.online.methods import load_method

    with pytest.raises(ValueError, match="is a hybrid on floor_gbt"):
        sa_runner(run, v, "cpu")
    with pytest.raises(ValueError, match="no online or benchmark runner"):
        load_method(run, "sa", v, "cpu")


def test_pipeline_passes_the_run_seed_as_the_hybrids_floor_seed(tmp_path, monkeypatch):
    """[sa] variants with residual: each seed's training gets floor_seed = the run seed (the floors stage's
    random_state), so every seed reads the same floor estimates; other variants get no floor_seed."""
    from satp.pipeline import stages as S
    from satp.stages import sa as sa_stage

    calls = []
    monkeypatch.setattr(sa_stage, "train_sa", lambda run, **kw: calls.append(kw))
    ctx = S.Ctx(config_path=tmp_path / "c.toml", out=tmp_path, report_dir=tmp_path, seed=7,
                config={"sa": {"seeds": [0, 1], "epochs": 2, "variants": [{}, dict(HYBRID)]}})
    S._sa(ctx)
    assert [(c.get("residual"), c["seed"], c.get("floor_seed")) for c in calls] == [
        (None, 0, None), (None, 1, None), ("floor_gbt", 0, 7), ("floor_gbt", 1, 7)]
    assert all(c["name_seed"] and c["epochs"] == 2 for c in calls)

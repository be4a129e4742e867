"""Stage 2: SA module shapes and labels, parameter count, training on a cache, frozen predictor, joint, CLI."""

from __future__ import annotations

import json

import duckdb
import numpy as np
import polars as pl
import pytest
import torch
from typer.testing import CliRunner

import satp.eval.bench as BE
import satp.stages.joint as J
import satp.engine.frozen as F
import satp.engine.batches as B
import satp.stages.predictor as P
import satp.stages.sa as S
import satp.engine.training as T
from satp.stages.cache import build_cache
from satp.contracts.cache_store import CacheStore
from satp.cli import app
from satp.io import file_hash, read_parquet_metadata
from satp.models.grip import GripConfig, GripPredictor
from satp.models.sa import (ESTIMATORS, FUSIONS, LABEL_DIM, LABELS, SAConfig, SAModule, count_parameters,
                            make_label, sa_loss, scores, step_estimates)
from tests._dummies import make_windows
from tests.conftest import TINY_GRIP

torch.set_num_threads(1)
TINY = TINY_GRIP
SMALL_SA = SAConfig(gf_hidden=8, hidden=8)


@pytest.fixture(scope="module")
def run(tiny_cached_run):
    """18 windows, V = 8, seed 2; 1-epoch TINY predictor; its cache (tests/conftest.py)."""
    return tiny_cached_run


@pytest.fixture(scope="module")
def trained(run):
    before = file_hash(run / "run" / "predictor" / "best.pt")
    res = S.train_sa(run / "run", epochs=6, batch_size=8, lr=3e-3, device="cpu", quiet=True)
    return res, before


def test_paper_configuration_parameter_count():
    sa = count_parameters(SAModule(SAConfig()))
    assert sa == 119_343
    assert sa + count_parameters(GripPredictor(GripConfig())) == 615_645


@pytest.mark.parametrize("fusion", FUSIONS)
@pytest.mark.parametrize("estimator", ESTIMATORS)
@pytest.mark.parametrize("label", LABELS)
def test_every_variant_output_shape_and_sign(fusion, estimator, label):
    torch.manual_seed(0)
    m = SAModule(SAConfig(fusion=fusion, estimator=estimator, label=label, feature_dim=16, gf_hidden=8, hidden=8))
    out = m(torch.randn(5, 6, 16), torch.randn(5, 6, 2) * 3)
    assert out.shape == (5, 6, LABEL_DIM[label])
    assert (out >= 0).all()
    assert step_estimates(out, label).shape == (5, 6)


def test_fusion_uses_prediction_only_when_configured():
    torch.manual_seed(0)
    f, p = torch.randn(3, 6, 16), torch.randn(3, 6, 2)
    for fusion, depends in (("concat", True), ("add", True), ("gf", False)):
        m = SAModule(SAConfig(fusion=fusion, feature_dim=16, gf_hidden=8, hidden=8))
        m.decoder.bias.data.fill_(1.0)  # keep the ReLU open
        changed = not torch.equal(m(f, p), m(f, p + 5.0))
        assert changed == depends, fusion


def test_labels_and_estimates_exact():
    pred = torch.tensor([[[1.0, 0.0], [2.0, 0.0], [3.0, 1.0]]])
    gt = torch.tensor([[[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]])
    assert make_label(pred, gt, "distance")[0, :, 0].tolist() == [1.0, 2.0, 2.0]
    assert make_label(pred, gt, "position")[0].tolist() == [[0.0, 1.0], [0.0, 2.0], [0.0, 2.0]]
    # per-step displacement errors: (0,1), (0,1), (0,0)
    assert make_label(pred, gt, "velocity")[0].tolist() == [[0.0, 1.0], [0.0, 1.0], [0.0, 0.0]]
    assert step_estimates(torch.tensor([[[3.0, 4.0], [0.0, 1.0]]]), "position").tolist() == [[5.0, 1.0]]
    # velocity: cumulative per-axis error (3,4) then (3,5) -> 5, sqrt(34)
    v = step_estimates(torch.tensor([[[3.0, 4.0], [0.0, 1.0]]]), "velocity")
    torch.testing.assert_close(v, torch.tensor([[5.0, 34 ** 0.5]]))
    sa, sf = scores(torch.tensor([[1.0, 2.0, 6.0]]))
    assert sa.tolist() == [3.0] and sf.tolist() == [6.0]
    # Eq. 2: mean over steps and values of |label - est|
    assert float(sa_loss(torch.zeros(1, 3, 2), make_label(pred, gt, "position"))) == pytest.approx(5 / 6)


def test_variant_names_round_trip():
    assert S.variant_name() == "concat-lstm-distance"
    assert S.variant_name("gf", "none", "velocity", "val") == "gf-none-velocity-src_val"
    assert S.variant_name(joint=True) == "concat-lstm-distance-joint"
    assert S.parse_variant("add-conv-position-src_val") == {
        "fusion": "add", "estimator": "conv", "label": "position", "source": "val", "joint": False,
        "frame": "world", "kinematics": False, "graph": True, "residual": None, "seed": None}
    with pytest.raises(ValueError):
        S.variant_name("sum", "lstm", "distance")


def test_training_lowers_the_loss_and_diagnostics_are_complete(run, trained):
    res, _ = trained
    hist = [h["train_loss"] for h in res["history"]]
    assert len(hist) == 6 and hist[-1] < 0.8 * hist[0]
    store = CacheStore(run / "run" / "cache")
    M, T_f = store.array("err").shape
    d = pl.read_parquet(res["diagnostics"])
    assert d.height == M * T_f
    assert d.select("sample_id", "slot", "step").unique().height == M * T_f
    assert sorted(d["step"].unique().to_list()) == list(range(1, T_f + 1))
    assert d.null_count().sum_horizontal().item() == 0 and np.isfinite(d["est"].to_numpy()).all()
    assert set(d["method"]) == {"sa"} and set(d["variant"]) == {"concat-lstm-distance"}
    assert set(d["pred_method"]) == {"predictor"} and set(d["pred_variant"]) == {"default"}
    assert (d["est"] >= 0).all()
    # score_ade = mean over steps of est, score_fde = last step
    agg = d.group_by("sample_id", "slot").agg(pl.col("est").mean().alias("m"), pl.col("est").last().alias("l"),
                                               pl.col("score_ade").first(), pl.col("score_fde").first())
    np.testing.assert_allclose(agg["m"], agg["score_ade"], rtol=1e-12)
    np.testing.assert_allclose(agg["l"], agg["score_fde"], rtol=1e-12)
    # est equals a fresh forward pass of the best checkpoint
    m = F.load_sa(run / "run", "concat-lstm-distance", "cpu")
    np.testing.assert_allclose(d["est"].to_numpy().reshape(M, T_f), S.estimate(m, store), rtol=1e-6)
    meta = read_parquet_metadata(res["diagnostics"])
    assert meta["variant"] == "concat-lstm-distance" and meta["cache_hash"] == S.cache_hash(store.path)


def test_diagnostics_join_predictions_in_duckdb(run, trained):
    res, _ = trained
    r = run / "run"
    n = duckdb.sql(f"""select count(*), count(p.err) from read_parquet('{res["diagnostics"]}') d
                      left join read_parquet('{r}/predictions/predictor__default.parquet') p
                      using (sample_id, slot, step)""").fetchall()[0]
    assert n[0] == n[1] > 0


def test_predictor_is_frozen(run, trained, monkeypatch):
    res, before = trained
    assert file_hash(run / "run" / "predictor" / "best.pt") == before
    # a second variant: the optimiser receives exactly the module's parameters, the predictor is never loaded
    seen = []
    real = T.torch.optim.Adam

    def spy(params, **kw):
        params = list(params)
        seen.append(params)
        return real(params, **kw)

    monkeypatch.setattr(T.torch.optim, "Adam", spy)
    monkeypatch.setattr(F, "load_predictor", lambda *a, **k: pytest.fail("stage 2 loaded the predictor"))
    r2 = S.train_sa(run / "run", fusion="gf", estimator="none", epochs=1, batch_size=8, device="cpu", quiet=True)
    assert len(seen) == 1 and sum(p.numel() for p in seen[0]) == r2["parameters"]
    pred_ids = {id(p) for p in F.build_adapter(TINY, 15.0, 2).parameters()}
    assert not pred_ids & {id(p) for p in seen[0]}
    assert file_hash(run / "run" / "predictor" / "best.pt") == before


def test_unchanged_variant_is_skipped(run, trained):
    res, _ = trained
    h = file_hash(run / "run" / "sa" / "concat-lstm-distance" / "best.pt")
    again = S.train_sa(run / "run", epochs=6, batch_size=8, lr=3e-3, device="cpu", quiet=True)
    assert again["skipped"] and again["best"] == res["best"]
    assert file_hash(run / "run" / "sa" / "concat-lstm-distance" / "best.pt") == h


def test_a_retrained_module_and_its_diagnostics_are_one_commit(tiny_cached_run, monkeypatch):
    """The new module folder, its diagnostics table (and the old table's removal) are entries of ONE journal
    (satp.commit), so a reader sees the old module with its table or the new one with its own."""
    import satp.commit as C

    run_dir = tiny_cached_run / "run"
    S.train_sa(run_dir, epochs=1, batch_size=8, device="cpu", quiet=True)
    old = pl.read_parquet(run_dir / "diagnostics" / "sa__concat-lstm-distance.parquet")
    commits = []
    real = C.Commit.commit

    def spy(self, *a, **k):
        commits.append({rel: dict(e) for rel, e in self.entries.items()})
        return real(self, *a, **k)

    monkeypatch.setattr(C.Commit, "commit", spy)
    res = S.train_sa(run_dir, epochs=2, batch_size=8, device="cpu", quiet=True, force=True)
    trains = [c for c in commits if "sa/concat-lstm-distance" in c]
    assert len(trains) == 1
    entries = trains[0]
    assert entries["sa/concat-lstm-distance"]["new"] and "src" in entries["sa/concat-lstm-distance"]
    assert entries["diagnostics/sa__concat-lstm-distance.parquet"]["new"]
    new = pl.read_parquet(run_dir / "diagnostics" / "sa__concat-lstm-distance.parquet")
    assert res["diagnostics"] == str(run_dir / "diagnostics" / "sa__concat-lstm-distance.parquet")
    assert new.height == old.height and not new["est"].equals(old["est"])  # the new module's estimates
    meta = read_parquet_metadata(run_dir / "diagnostics" / "sa__concat-lstm-distance.parquet")
    assert meta["checkpoint_hash"] == file_hash(run_dir / "sa" / "concat-lstm-distance" / "best.pt")


def test_val_source_learns_from_val_rows_only(tmp_path):
    # val samples of the dummy are t0 = 0.5, 2, 3.5, ... s (every 1.5 s) of one record: enough for a time split
    make_windows(tmp_path / "data" / "windows", n_samples=90, V=4, seed=2)
    P.train_predictor(tmp_path / "data", tmp_path / "run", epochs=1, batch_size=16, device="cpu", config=TINY,
                      quiet=True)
    build_cache(tmp_path / "run", device="cpu", batch_size=32, quiet=True)
    store = CacheStore(tmp_path / "run" / "cache")
    fit_rows, val_rows = S.source_rows(store, "val", seed=0)
    split = store.index["split"].to_numpy()
    assert set(split[fit_rows]) == {"val"} and set(split[val_rows]) == {"val"}
    assert not set(fit_rows) & set(val_rows) and len(fit_rows) > len(val_rows) > 0
    sid = store.index["sample_id"].to_numpy()
    t0 = pl.read_parquet(tmp_path / "data" / "windows" / "samples.parquet").sort("sample_id")["t0"].to_numpy()
    fit_t, hold_t = t0[np.unique(sid[fit_rows])], t0[np.unique(sid[val_rows])]
    # held out in time, not by sample: every fitted window ends 6 s (one window) before a held-out one starts
    assert (fit_t + 3.0 + 6.0).max() <= (hold_t - 2.5).min()
    res = S.train_sa(tmp_path / "run", source="val", label="position", epochs=1, batch_size=8, device="cpu",
                     config=SMALL_SA, quiet=True)
    assert res["variant"] == "concat-lstm-position-src_val" and res["fit_rows"] == len(fit_rows)
    d = pl.read_parquet(res["diagnostics"])
    assert set(d["variant"]) == {"concat-lstm-position-src_val"} and d.height == store.array("err").size
    with pytest.raises(NotImplementedError, match="kfold"):
        S.source_rows(store, "kfold")


def test_frame_fn_estimates_every_present_agent(run, trained):
    model, meta = F.load_predictor(run / "run", "cpu")
    frame = BE.sa_frame_fn(model, meta, F.load_sa(run / "run", device="cpu"), "cpu")
    from satp.contracts.window_store import WindowStore

    store = WindowStore(run / "data" / "windows")
    batch = B.gather_batch(store, np.array([0]))
    out, est = frame(batch)
    assert est.shape == (int(batch["present"].sum()), 6) and out.pred_rel.shape[0] == est.shape[0]


def test_joint_training_writes_predictions_and_diagnostics(run):
    r = run / "run"
    res = J.train_joint(run / "data", r, lam=0.1, epochs=1, batch_size=6, device="cpu", grip_config=TINY,
                        sa_config=SMALL_SA, min_steps=2, quiet=True)
    budget = json.loads((r / "joint" / "budget.json").read_text())
    assert budget["min_steps"] == 2 and budget["steps"] >= 2 and budget["val_rows"] > 0
    p = pl.read_parquet(r / "predictions" / "joint__default.parquet")
    d = pl.read_parquet(r / "diagnostics" / "sa__concat-lstm-distance-joint.parquet")
    M = CacheStore(r / "cache").array("err").shape[0]
    assert p.height == d.height == M * 6
    assert set(p["method"]) == {"joint"} and set(d["pred_method"]) == {"joint"}
    assert set(d["variant"]) == {"concat-lstm-distance-joint"}
    j = p.join(d, on=["sample_id", "slot", "step"], how="inner")
    assert j.height == p.height
    assert res["parameters"]["sa"] == count_parameters(SAModule(SAConfig(feature_dim=16, gf_hidden=8, hidden=8)))
    sa = F.load_sa(r, "concat-lstm-distance-joint", "cpu")
    assert isinstance(sa, SAModule)
    # normalised like the two-stage module (fitted on the predictor's features, not the identity)
    assert not torch.equal(sa.feat_std, torch.ones_like(sa.feat_std)) and float(sa.pos_scale) != 1.0
    two_stage = F.load_sa(r, "concat-lstm-distance", "cpu") if (r / "sa" / "concat-lstm-distance").is_dir() else None
    assert two_stage is None or set(dict(sa.named_buffers())) == set(dict(two_stage.named_buffers()))


def test_joint_model_its_cache_predictions_and_diagnostics_are_one_commit(tiny_cached_run, monkeypatch):
    """The retrained joint model (with its cache), its predictions and diagnostics, and the old ones' removal are
    entries of ONE journal; the diagnostics equal what diagnose_sa computes from the committed model."""
    import satp.commit as C

    r = tiny_cached_run / "run"
    kw = dict(lam=0.1, epochs=1, batch_size=6, device="cpu", grip_config=TINY, sa_config=SMALL_SA, quiet=True)
    J.train_joint(tiny_cached_run / "data", r, **kw)
    commits, real = [], C.Commit.commit

    def spy(self, *a, **k):
        commits.append({rel: dict(e) for rel, e in self.entries.items()})
        return real(self, *a, **k)

    monkeypatch.setattr(C.Commit, "commit", spy)
    res = J.train_joint(tiny_cached_run / "data", r, force=True, seed=1, **kw)
    mine = [c for c in commits if "joint" in c]
    assert len(mine) == 1
    e = mine[0]
    assert e["joint"]["new"] and e["predictions/joint__default.parquet"]["new"]
    assert e["diagnostics/sa__concat-lstm-distance-joint.parquet"]["new"]
    assert not (r / ".joint-outputs.new").exists()
    assert res["diagnostics"] == str(r / "diagnostics" / "sa__concat-lstm-distance-joint.parquet")
    d = pl.read_parquet(r / "diagnostics" / "sa__concat-lstm-distance-joint.parquet")
    assert set(d["pred_method"]) == {"joint"}
    S.diagnose_sa(r, "concat-lstm-distance-joint", "cpu")  # recomputed from the committed model and cache
    again = pl.read_parquet(r / "diagnostics" / "sa__concat-lstm-distance-joint.parquet")
    assert again.equals(d)  # the committed table is what the entry point computes from the committed model
    assert read_parquet_metadata(r / "predictions" / "joint__default.parquet")["joint_checkpoint_hash"] == \
        file_hash(r / "joint" / "best.pt")


def test_cli_help_and_train(run):
    runner = CliRunner()
    for cmd in ("sa", "joint"):
        out = runner.invoke(app, ["train", cmd, "--help"])
        assert out.exit_code == 0 and "Example:" in out.output
    out = runner.invoke(app, ["train", "sa", str(run / "run"), "--fusion", "add", "--estimator", "conv",
                              "--epochs", "1", "--batch-size", "8", "--device", "cpu"])
    assert out.exit_code == 0, out.output
    assert (run / "run" / "diagnostics" / "sa__add-conv-distance.parquet").exists()


def test_fused_self_aware_inference_equals_the_two_calls(tmp_path):
    """predict_with_sa (predictor decoders + the module's Seq2Seq in one pass) = predict, then module."""
    import torch

    from satp.models.base import GripAdapter
    from satp.models.grip import GripConfig, GripPredictor
    from satp.models.sa import SAConfig, SAModule
    from satp.engine.batches import gather_batch
    from satp.engine.runners import predict_with_sa
    from satp.contracts.window_store import WindowStore
    from tests._dummies import make_windows

    torch.manual_seed(0)
    store = WindowStore(make_windows(tmp_path / "w", n_samples=4, V=16))
    adapter = GripAdapter(GripPredictor(GripConfig(num_node=16)), 15.0, 2).eval()
    module = SAModule(SAConfig()).eval()
    batch = gather_batch(store, [0, 1, 2])
    with torch.no_grad():
        out, est = predict_with_sa(adapter, module, batch, "present")
        ref = adapter.predict(batch, "present")
        ref_est = module(ref.feature, ref.pred_rel)
    assert torch.equal(out.idx, ref.idx)
    assert torch.allclose(out.pred_rel, ref.pred_rel, atol=1e-5, rtol=0)
    assert torch.allclose(est, ref_est, atol=1e-5, rtol=0)


def test_the_full_module_runs_eagerly_beside_the_predictor(tmp_path):
    """fusion "full" has no Seq2Seq: no inference plan fuses it, and predict_with_sa = predict, then the module
    on the packed history (the online API's and the runners' path)."""
    import torch

    from satp.models.base import GripAdapter
    from satp.models.grip import GripConfig, GripPredictor
    from satp.models.sa import SAConfig, SAModule
    from satp.engine.batches import gather_batch, packed_hist
    from satp.engine.runners import inference_plan, predict_with_sa
    from satp.contracts.window_store import WindowStore
    from tests._dummies import make_windows

    torch.manual_seed(0)
    store = WindowStore(make_windows(tmp_path / "w", n_samples=4, V=16))
    adapter = GripAdapter(GripPredictor(GripConfig(num_node=16)), 15.0, 2).eval()
    module = SAModule(SAConfig(fusion="full", estimator="mlp", frame="agent", kinematics=True)).eval()
    assert module.gf is None and inference_plan(adapter, module) is None
    batch = gather_batch(store, [0, 1, 2])
    with torch.no_grad():
        out, est = predict_with_sa(adapter, module, batch, "present")
        ref = adapter.predict(batch, "present")
        ref_est = module(ref.feature, ref.pred_rel, packed_hist(batch, ref.idx))
    assert est.shape == (len(ref.idx), 6, 1) and torch.equal(est, ref_est)

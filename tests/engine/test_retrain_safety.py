"""A failed or killed retrain never deletes the trained model, and outputs never outlive their model (issue 16, item 11)."""

from __future__ import annotations

import shutil
from pathlib import Path

import polars as pl
import pytest
import torch

import satp.engine.frozen as F
import satp.engine.batches as B
import satp.stages.predictor as P
import satp.stages.sa as S
from satp.eval.bench import bench_inference
from satp.contracts.cache_store import CacheStore
from satp.io import file_hash
from satp.models.sa import SAConfig
from tests.conftest import TINY_GRIP

torch.set_num_threads(1)
TINY = TINY_GRIP
SMALL_SA = SAConfig(gf_hidden=8, hidden=8)
VARIANT = "concat-lstm-distance"
PRED_KW = dict(epochs=1, batch_size=6, device="cpu", config=TINY, quiet=True)
SA_KW = dict(epochs=1, batch_size=8, device="cpu", config=SMALL_SA, quiet=True)


@pytest.fixture(scope="module")
def base(tiny_cached_run):
    """The session's tiny run (tests/conftest.py: trained with PRED_KW) plus one SA variant."""
    S.train_sa(tiny_cached_run / "run", **SA_KW)
    return tiny_cached_run


@pytest.fixture
def root(base, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(base, dst)
    return dst


def snapshot(run: Path) -> dict[str, str]:
    """Hashes of every visible file of the run (models, manifests, predictions, diagnostics)."""
    return {str(p.relative_to(run)): file_hash(p) for p in sorted(run.rglob("*"))
            if p.is_file() and not any(part.startswith(".") for part in p.relative_to(run).parts)}


def test_fixture_has_model_and_outputs(base):
    snap = snapshot(base / "run")
    for f in ("predictor/best.pt", "predictor/manifest.json", f"sa/{VARIANT}/best.pt", f"sa/{VARIANT}/manifest.json",
              "predictions/predictor__default.parquet", f"diagnostics/sa__{VARIANT}.parquet"):
        assert f in snap


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
@pytest.mark.parametrize("bad", [{"device": "cuda"}, {"batch_size": 0}, {"lr": 0.0}])
def test_bad_arguments_touch_nothing(root, bad):
    run = root / "run"
    before = snapshot(run)
    with pytest.raises(ValueError):
        P.train_predictor(root / "data", run, **{**PRED_KW, "epochs": 2, **bad})
    with pytest.raises(ValueError):
        S.train_sa(run, **{**SA_KW, "epochs": 2, **bad})
    assert snapshot(run) == before
    assert not list(run.rglob(".*.new"))


def _raise_on_second_epoch(monkeypatch, module, name: str, per_epoch: int) -> None:
    real = getattr(module, name)
    calls = {"n": 0}

    def loss(*a, **k):
        calls["n"] += torch.is_grad_enabled()  # training batches only (validation runs under no_grad)
        if calls["n"] > per_epoch:
            raise KeyboardInterrupt("killed in epoch 2")
        return real(*a, **k)

    monkeypatch.setattr(module, name, loss)


def test_killed_predictor_retrain_keeps_old_model_then_resumes(root, monkeypatch):
    run = root / "run"
    ens = [run / "predictions" / "ensemble__default.parquet", run / "diagnostics" / "ensemble__default.parquet"]
    for p in ens:  # the ensemble's tables: its member 0 is this predictor
        pl.DataFrame({"pred_method": ["ensemble"]}).write_parquet(p)
    before = snapshot(run)
    n_train = len(B.split_ids(P.WindowStore(B.windows_path(root / "data")), "train"))
    _raise_on_second_epoch(monkeypatch, P, "batch_loss", -(-n_train // 6))
    with pytest.raises(KeyboardInterrupt):
        P.train_predictor(root / "data", run, **{**PRED_KW, "epochs": 2, "lr": 3e-3})
    assert snapshot(run) == before  # the old model (and its outputs) is still the visible one
    adapter, meta = F.load_predictor(run, "cpu")
    assert meta["train_config"]["lr"] == 1e-3
    assert (run / ".predictor.new" / "last.pt").exists()
    monkeypatch.undo()
    res = P.train_predictor(root / "data", run, **{**PRED_KW, "epochs": 2, "lr": 3e-3})
    assert res["epochs_run"] == 1 and len(res["history"]) == 2  # resumed after the completed epoch
    assert not (run / ".predictor.new").exists()
    assert F.load_predictor(run, "cpu")[1]["train_config"]["lr"] == 3e-3
    # the old predictor's predictions and the diagnostics of its trajectories went with it
    assert not (run / "predictions" / "predictor__default.parquet").exists()
    assert not (run / "diagnostics" / f"sa__{VARIANT}.parquet").exists()
    assert not any(p.exists() for p in ens)


def test_killed_sa_retrain_keeps_old_variant_then_replaces_diagnostics(root, monkeypatch):
    run = root / "run"
    before = snapshot(run)
    fit_rows, _ = S.source_rows(CacheStore(run / "cache"), "train", 0)
    _raise_on_second_epoch(monkeypatch, S, "sa_loss", -(-len(fit_rows) // 8))
    with pytest.raises(KeyboardInterrupt):
        S.train_sa(run, **{**SA_KW, "epochs": 2, "lr": 3e-3})
    assert snapshot(run) == before
    F.load_sa(run, VARIANT, "cpu")
    assert (run / "sa" / f".{VARIANT}.new" / "last.pt").exists()
    monkeypatch.undo()
    diag = run / "diagnostics" / f"sa__{VARIANT}.parquet"
    old_diag = file_hash(diag)
    res = S.train_sa(run, **{**SA_KW, "epochs": 2, "lr": 3e-3})
    assert res["epochs_run"] == 1 and not res["skipped"]
    assert not (run / "sa" / f".{VARIANT}.new").exists()
    assert file_hash(diag) != old_diag  # rewritten by the new module, in the same step as the swap
    assert res["summary"] and Path(res["diagnostics"]) == diag
    assert S.load_checkpoint(run / "sa" / VARIANT / "best.pt")["train_config"]["lr"] == 3e-3
    # killed after the swap but before the diagnostics: a rerun writes them from the committed module
    diag.unlink()
    again = S.train_sa(run, **{**SA_KW, "epochs": 2, "lr": 3e-3})
    assert again["skipped"] and diag.exists()


def test_bench_inference_times_exactly_the_named_variant(root):
    run = root / "run"
    with pytest.raises(ValueError, match="sa:gf-none-distance"):
        bench_inference(run, frames=1, threads=1, device="cpu", warmup=0, quiet=True,
                        methods=["predictor", "sa:gf-none-distance"])
    (run / "sa" / VARIANT).rename(run / "sa" / "gf-lstm-distance")  # another variant, not the paper's
    with pytest.raises(ValueError, match=f"sa:{VARIANT}"):
        bench_inference(run, frames=1, threads=1, device="cpu", warmup=0, quiet=True)
    assert not (run / "efficiency.parquet").exists()

"""The SA module attaches to another predictor: a graph-free GRU encoder-decoder, cached and diagnosed."""

from __future__ import annotations

import numpy as np
import polars as pl
import torch

import satp.engine.batches as B
import satp.stages.sa as S
from satp.stages.cache import cache_predictor
from satp.contracts.cache_store import CacheStore
from satp.models.base import Predictor
from satp.models.simple import GRUPredictor
from satp.stages.predictor import train_gru_predictor
from satp.contracts.window_store import WindowStore
from tests._dummies import make_windows

torch.set_num_threads(1)


def test_gru_predictor_interface_and_packing(tmp_path):
    make_windows(tmp_path / "w", n_samples=6, V=6, seed=4)
    store = WindowStore(tmp_path / "w")
    torch.manual_seed(0)
    m = GRUPredictor(hidden=8).eval()
    assert isinstance(m, Predictor)
    batch = B.gather_batch(store, np.arange(6))
    with torch.no_grad():
        out = m.predict(batch, "present")
        tgt = m.predict(batch, "target")
    n = int(batch["present"].sum())
    assert out.pred_rel.shape == (n, 6, 2) and out.feature.shape == (n, 6, 8)
    assert torch.equal(out.idx, batch["present"].reshape(-1).nonzero().squeeze(1))
    # per-agent model: the target rows equal the same agents' rows among all present agents
    pos = torch.searchsorted(out.idx, tgt.idx)
    torch.testing.assert_close(tgt.pred_rel, out.pred_rel[pos])


def test_sa_trains_on_the_gru_predictors_cache(tmp_path):
    make_windows(tmp_path / "data" / "windows", n_samples=15, V=8, seed=6)
    model, res = train_gru_predictor(tmp_path / "data" / "windows", tmp_path / "gru", epochs=2, batch_size=5,
                                     hidden=16, device="cpu", quiet=True)
    assert len(res["history"]) == 2
    run = tmp_path / "run"
    c = cache_predictor(model, tmp_path / "data" / "windows", run / "cache", run, method="gru", quiet=True)
    store = CacheStore(run / "cache")
    assert store.array("graph_features").shape == (c["rows"], 6, 16)
    out = S.train_sa(run, epochs=3, batch_size=8, lr=3e-3, device="cpu", quiet=True)
    assert out["parameters"] == S.count_parameters(S.SAModule(S.SAConfig(feature_dim=16)))
    hist = [h["train_loss"] for h in out["history"]]
    assert hist[-1] < hist[0]
    d = pl.read_parquet(out["diagnostics"])
    assert d.height == c["rows"] * 6 and np.isfinite(d["est"].to_numpy()).all()
    assert set(d["pred_method"]) == {"gru"}

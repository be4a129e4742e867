"""The self-awareness module learns a learnable signal: on a synthetic cache whose error is a known
function of its inputs, a few hundred optimiser steps reach SAS > 0.9 on held-out rows."""

from __future__ import annotations

import numpy as np
import polars as pl
import torch

from satp.contracts.cache_store import write_cache
from satp.eval.metrics import sas
from satp.stages.sa import train_sa


def _cache(root, n=3000, seed=0, n_eval=500):
    """Errors grow with the predicted displacement (|pred_t| * 0.3) and with feature channel 0; the last
    2 * n_eval rows are validation then test rows."""
    rng = np.random.default_rng(seed)
    T_h, T_f, F = 6, 6, 16
    feat = rng.normal(size=(n, T_h, F)).astype(np.float32)
    speed = rng.uniform(0.0, 2.0, n)  # m per step
    heading = rng.uniform(-np.pi, np.pi, n)
    steps = np.arange(1, T_f + 1)
    pred = (speed[:, None, None] * steps[None, :, None]
            * np.stack([np.cos(heading), np.sin(heading)], -1)[:, None, :]).astype(np.float32)
    err = (0.3 * np.linalg.norm(pred, axis=-1) * (1 + 0.5 * np.tanh(feat[:, -1:, 0]))).astype(np.float32)
    ang = rng.uniform(-np.pi, np.pi, (n, T_f))
    gt = pred + err[..., None] * np.stack([np.cos(ang), np.sin(ang)], -1).astype(np.float32)
    hist = -(speed[:, None, None] * np.arange(T_h - 1, -1, -1)[None, :, None]
             * np.stack([np.cos(heading), np.sin(heading)], -1)[:, None, :]).astype(np.float32)
    split = np.array(["train"] * (n - 2 * n_eval) + ["val"] * n_eval + ["test"] * n_eval)
    index = pl.DataFrame({"row": np.arange(n), "sample_id": np.arange(n), "slot": np.zeros(n, np.int16),
                          "track_id": [str(i) for i in range(n)], "dataset": ["sind"] * n, "record": ["r"] * n,
                          "agent_type": ["car"] * n, "agent_group": ["small_vehicle"] * n, "split": split})
    meta = {"feature_dim": F, "history": T_h, "future": T_f, "hz": 2.0, "method": "predictor", "variant": "default"}
    write_cache(root / "cache", {"graph_features": feat, "pred": pred, "gt": gt, "hist": hist,
                                 "err": np.linalg.norm(pred - gt, axis=-1).astype(np.float32)}, index, meta)
    return split


def test_module_learns_a_known_error_function(tmp_path):
    torch.set_num_threads(1)
    split = _cache(tmp_path, n=1500, n_eval=250)  # SAS 0.995 / 0.997 (3,000 rows, batch 256: 0.997 / 0.998)
    res = train_sa(tmp_path, epochs=30, batch_size=128, lr=3e-3, device="cpu", quiet=True)
    assert res["history"][-1]["epoch"] * 8 >= 200  # a few hundred optimiser steps (1000 rows / 128 = 8 per epoch)
    assert sum(h["steps"] for h in res["history"]) == res["history"][-1]["epoch"] * 8
    d = pl.read_parquet(res["diagnostics"]).filter(pl.col("step") == 6).sort("sample_id")
    err = np.load(tmp_path / "cache" / "err.npy")
    test = split == "test"
    assert sas(err[test].mean(1), d["score_ade"].to_numpy()[test]) > 0.9
    assert sas(err[test, -1], d["score_fde"].to_numpy()[test]) > 0.9


def test_full_module_learns_and_its_nograph_ablation_misses_the_graph_part(tmp_path):
    """The error's factor (1 + 0.5 tanh(feature channel 0)) is visible only in the graph feature: the full
    module ranks it (SAS > 0.9), the zeroed-graph ablation cannot (clearly lower)."""
    torch.set_num_threads(1)
    split = _cache(tmp_path)
    err = np.load(tmp_path / "cache" / "err.npy")
    test = split == "test"
    got = {}
    for graph in (True, False):
        res = train_sa(tmp_path, fusion="full", estimator="mlp", frame="agent", kinematics=True, graph=graph,
                       epochs=3, min_steps=200, batch_size=128, lr=1e-3, device="cpu", quiet=True)
        assert res["history"][-1]["epoch"] == 13 and sum(h["steps"] for h in res["history"]) == 208
        d = pl.read_parquet(res["diagnostics"]).filter(pl.col("step") == 6).sort("sample_id")
        got[graph] = sas(err[test].mean(1), d["score_ade"].to_numpy()[test])
    assert got[True] > 0.9 and got[True] - got[False] > 0.05, got

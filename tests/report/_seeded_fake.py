"""A fake multi-seed run for the verdict, budget, seed, calibration, replay and Markdown tests.

``make_seeded_run(out)`` builds :func:`tests._report_fake.make_fake_run` and adds what a converged multi-seed
run writes: the self-awareness module's default variant with seeds 1 and 2 beside the unsuffixed one
(``concat-lstm-distance-seed1``, ``-seed2``), MU's NMaP with ``seed1`` / ``seed2``, two floors (one seed),
constant-velocity trajectories, ``budget.json`` files (two of them under half the predictor's steps),
``coverage.parquet`` at alphas 0.1 / 0.2 and one replay folder whose latency metadata holds the
predicting frames' statistics.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from satp.contracts import schemas
from satp.contracts.layout import RunLayout
from satp.contracts.outputs import AGENT_COLUMNS, write_diagnostics, write_predictions
from satp.contracts.window_store import WindowStore
from satp.io import write_json, write_parquet
from tests._report_fake import SA, _est, _metric_rows, _per_agent, _traj, make_fake_run

#: seeded diagnostics: (method, variant, noise of its estimate)
SEEDED = [("sa", f"{SA}-seed1", 0.3), ("sa", f"{SA}-seed2", 0.45), ("mu_nmap", "seed1", 1.1),
          ("mu_nmap", "seed2", 1.3), ("floor_speed", "default", 0.9), ("floor_fitted", "default", 0.32)]
#: training folder -> optimiser steps (predictor 600: under half is < 300)
BUDGETS = {"predictor": 600, f"sa/{SA}": 700, f"sa/{SA}-seed1": 700, f"sa/{SA}-seed2": 650,
           "sa/gf-none-distance": 100, "baselines/mu": 400, "baselines/mu/seed1": 400, "baselines/mu/seed2": 420,
           "baselines/ensemble/member_1": 250, "baselines/ae": 900, "joint": 600}
UNDER = {("sa", "gf-none-distance"), ("ensemble", "member_1")}
#: replay latency: every frame (empty ones included) against the predicting frames only
LATENCY_ALL = {"frames": 100, "p50_ms": 0.14, "p95_ms": 50.0, "p99_ms": 60.0, "max_ms": 70.0}
LATENCY_PRED = {"frames": 58, "agents_mean": 6.5, "p50_ms": 46.7, "p95_ms": 55.5, "p99_ms": 61.0, "max_ms": 70.0}
#: joint coverage at alpha 0.1 per (dataset, method, variant); the shift set misses the target for mu_nmap
COVERAGE = {("sind", "sa", SA): 0.905, ("sind", "sa", f"{SA}-seed1"): 0.895, ("sind", "sa", f"{SA}-seed2"): 0.91,
            ("sind", "mu_nmap", "default"): 0.9, ("sind", "floor_fitted", "default"): 0.89,
            ("interaction", "sa", SA): 0.88, ("interaction", "mu_nmap", "default"): 0.80,
            ("interaction", "floor_fitted", "default"): 0.915}


def _budget(steps: int) -> dict:
    return {"epochs": 10, "max_epochs": 20, "best_epoch": 7, "steps": steps, "samples_per_epoch": steps * 32,
            "batch_size": 32, "lr": 1e-3, "patience": 3, "seconds": steps / 10.0, "stopped_early": True,
            "converged": True, "metric": "val_loss"}


def _coverage(run: Path) -> None:
    rows = []
    for (ds, m, v), cov in COVERAGE.items():
        for alpha, shift_cov in ((0.1, cov), (0.2, cov - 0.1)):
            for cal in ("global", "mondrian"):
                rows.append({"dataset": ds, "test_set": ds, "split": "test", "agent_group": "all", "method": m, "variant": v,
                             "pred_method": "predictor", "pred_variant": "default", "alpha": alpha, "mode": "joint",
                             "calibration": cal, "shift": ds == "interaction", "n": 50, "n_calib": 40,
                             "joint_coverage": shift_cov, "joint_coverage_lo": shift_cov - 0.05,
                             "joint_coverage_hi": min(shift_cov + 0.05, 1.0), "mean_step_coverage": shift_cov,
                             "mean_radius": 2.0, "median_radius": 1.9, "area": 30.0, "inf_fraction": 0.0,
                             "mean_finite_radius": 2.0})
    df = schemas.load("coverage").conform(pl.DataFrame(rows))
    write_parquet(df.to_arrow(), run / "coverage.parquet")


def make_seeded_run(out: str | Path, n_samples: int = 30, seed: int = 0) -> Path:
    """Write the fake multi-seed pipeline out directory; return ``out``."""
    out = make_fake_run(out, n_samples=n_samples, seed=seed)
    run = out / "run"
    store = WindowStore(out / "data" / "windows")
    index = store.index.filter(pl.col("is_target") & (pl.col("split") == "test")).sort("sample_id", "slot")
    index = index.select(AGENT_COLUMNS)
    rng = np.random.default_rng(seed + 100)
    pred = pl.read_parquet(run / "predictions" / "predictor__default.parquet").sort("sample_id", "slot", "step")
    T = int(pred["step"].max())
    pxy = pred.select("pred_x", "pred_y").to_numpy().reshape(-1, T, 2)
    gxy = pred.select("gt_x", "gt_y").to_numpy().reshape(-1, T, 2)
    cv_pred, cv_gt = _traj(index, store, rng, 0.3)
    write_predictions(run, "cv", "default", index, cv_pred, cv_gt, metadata={"fake": True})
    rows = pl.read_parquet(run / "metrics.parquet").to_dicts()
    for m, v, noise in SEEDED:
        est = _est(pxy, gxy, rng, noise)
        write_diagnostics(run, m, v, "predictor", "default", index, est, est.mean(1), est[:, -1],
                          metadata={"fake": True})
        rows += _metric_rows("I", m, v, _per_agent(index, pxy, gxy, est), ("ade", "fde"), seed=seed)
    msch = schemas.load("metrics")
    write_parquet(msch.conform(pl.DataFrame(rows, infer_schema_length=None)).to_arrow(), run / "metrics.parquet")
    for folder, steps in BUDGETS.items():
        write_json(run / folder / "budget.json", _budget(steps))
    _coverage(run)
    rep = RunLayout(run).replay("rec_1")
    rep.mkdir(parents=True, exist_ok=True)
    lat = pl.DataFrame([{"method": "sa", "variant": SA, "device": "cpu", "threads": 2, "agents_mean": 4.0,
                         **LATENCY_ALL}])
    write_parquet(lat.to_arrow(), rep / "latency.parquet", metadata={"predicting_steps": LATENCY_PRED})
    return out

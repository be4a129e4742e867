"""A small fake pipeline out directory for the report, query and notebook tests.

``make_fake_run(out)`` writes ``out/data`` (windows via ``tests._dummies.make_windows``,
with the odd test samples relabelled as an ``interaction`` shift set, plus tiny
hive ``tracks`` and ``tracks_2hz`` tables) and ``out/run`` (run.json, configs,
schema-conformant predictions and diagnostics written by ``satp.contracts.outputs``,
metrics for Tables I-VI computed with ``satp.eval.metrics``, and efficiency).
Predictions are the truth plus a random walk whose size varies per agent;
diagnostics estimate the true error with method-specific noise, so SAS is
positive and differs between methods.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import polars as pl

from satp.eval import metrics as M
from satp.contracts import schemas
from satp.io import write_json, write_parquet
from satp.contracts.outputs import AGENT_COLUMNS, write_diagnostics, write_predictions
from satp.contracts.tables import partition_path
from satp.contracts.window_store import WindowStore
from tests._dummies import make_windows

SA = "concat-lstm-distance"
JOINT = "concat-lstm-distance-joint"
SA_VARIANTS = (SA, "gf-none-distance", "gf-lstm-distance", "add-mlp-distance", "concat-conv-distance",
               "concat-lstm-position", "concat-lstm-velocity")
#: diagnostic method -> (variant, pred_method, pred_variant, noise of its estimate)
BASELINES = {
    "mu_nmap": ("default", "mu", "default", 1.2),
    "mu_entropy": ("default", "mu", "default", 0.8),
    "mc_dropout": ("default", "mc_dropout", "default", 0.6),
    "ensemble": ("default", "ensemble", "default", 0.4),
    "ae": ("default", "predictor", "default", 0.9),
}


def _relabel(windows: Path) -> None:
    """Mark odd test samples as dataset 'interaction' (record 'va0'): a second test-only dataset."""
    for name in ("index.parquet", "samples.parquet"):
        df = pl.read_parquet(windows / name)
        shift = (pl.col("split") == "test") & (pl.col("sample_id") % 2 == 1)
        df = df.with_columns(
            pl.when(shift).then(pl.lit("interaction")).otherwise(pl.col("dataset")).alias("dataset"),
            pl.when(shift).then(pl.lit("va0")).otherwise(pl.col("record")).alias("record"),
        )
        df.write_parquet(windows / name)


def _tracks(data: Path, store: WindowStore) -> None:
    """Tiny hive tracks / tracks_2hz tables from the windows' history positions (world m)."""
    idx = store.index.filter(pl.col("sample_id") < 4)
    h = np.asarray(store.array("hist_xy"))
    org = np.asarray(store.array("origin"))
    s, v = idx["sample_id"].to_numpy(), idx["slot"].to_numpy()
    T = h.shape[2]
    xy = h[s, :, :, v] + org[s][:, :, None]  # (M, 2, T)
    base = idx.select("dataset", "record", "track_id", "agent_type", "agent_group")
    df = base.select(pl.all().repeat_by(T).explode()).with_columns(
        pl.lit("dummy").alias("location"), pl.col("agent_type").alias("raw_agent_type"),
        pl.Series("frame", np.tile(np.arange(T), len(s)).astype(np.int64)),
        pl.Series("t", np.tile(np.arange(T) * 0.5, len(s))),
        pl.Series("x", xy[:, 0].ravel()), pl.Series("y", xy[:, 1].ravel()),
        *(pl.lit(None, dtype=pl.Float64).alias(c) for c in ("vx", "vy", "heading", "length", "width")),
    )
    sch = schemas.load("tracks")
    for name in ("tracks", "tracks_2hz"):
        for (ds, rec), g in df.group_by("dataset", "record"):
            out = sch.conform(g, exclude_partitions=True)
            write_parquet(out.to_arrow(), partition_path(data / name, dataset=ds, record=rec))


def _traj(index: pl.DataFrame, store: WindowStore, rng, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(pred, gt) world positions (M, T_f, 2) for the agents of ``index``."""
    s, v = index["sample_id"].to_numpy(), index["slot"].to_numpy()
    gt = np.asarray(store.array("fut_xy"))[s, :, :, v].transpose(0, 2, 1) + np.asarray(store.array("origin"))[s][:, None]
    size = rng.lognormal(np.log(scale), 0.8, size=(len(s), 1, 1))
    pred = gt + np.cumsum(rng.normal(0, 1, size=gt.shape), axis=1) * size
    return pred, gt


def _est(pred, gt, rng, noise: float) -> np.ndarray:
    err = np.linalg.norm(pred - gt, axis=-1)
    return err * rng.lognormal(0, noise, size=err.shape)


def _metric_rows(table, method, variant, per_agent: pl.DataFrame, kinds, groups=False, seed=0) -> list[dict]:
    """Metrics rows from per-agent columns err_<kind>, score_<kind>."""
    rows = []
    by = ["dataset", "split"] + (["agent_group"] if groups else [])
    for key, g in sorted(per_agent.group_by(by), key=lambda t: t[0]):
        for k in kinds:
            e, s = g[f"err_{k}"].to_numpy(), g[f"score_{k}"].to_numpy()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                sas = M.sas(e, s)
                lo, hi = M.sas_bootstrap(e, s, n_boot=40, seed=seed)
            rows.append({
                "paper_table": table, "method": method, "variant": variant, "dataset": key[0], "test_set": key[0],
                "split": key[1],
                "error_kind": k, "agent_group": key[2] if groups else "all", "n": int(e.size),
                "mean_error": float(e.mean()), "aucoc_random": M.aucoc_random(e), "aucoc": M.aucoc(e, s),
                "aucoc_optimal": M.aucoc_optimal(e), "sas": sas, "sas_lo": lo, "sas_hi": hi,
            })
    return rows


def _per_agent(index: pl.DataFrame, pred, gt, est) -> pl.DataFrame:
    err = np.linalg.norm(pred - gt, axis=-1)
    cols = {"err_ade": err.mean(1), "err_fde": err[:, -1], "score_ade": est.mean(1), "score_fde": est[:, -1]}
    for t in range(err.shape[1]):
        cols[f"err_step{t + 1}"], cols[f"score_step{t + 1}"] = err[:, t], est[:, t]
    return index.select("dataset", "split", "agent_group").with_columns(**{k: pl.Series(v) for k, v in cols.items()})


def make_fake_run(out: str | Path, n_samples: int = 48, V: int = 8, seed: int = 0, baselines: bool = True) -> Path:
    """Write a fake pipeline out directory (``out/data``, ``out/run``); return ``out``.

    ``baselines=False`` writes only the predictor and the self-awareness module
    (a run whose Table I has one row and which has no Table IV).
    """
    out = Path(out)
    data, run = out / "data", out / "run"
    make_windows(data / "windows", n_samples=n_samples, V=V, seed=seed)
    _relabel(data / "windows")
    store = WindowStore(data / "windows")
    _tracks(data, store)
    rng = np.random.default_rng(seed)
    write_json(run / "run.json", {"data_dir": "../data", "seed": seed, "pipeline": "fake"})
    write_json(run / "predictor" / "config.json", {"seed": seed + 1, "epochs": 2, "lr": 1e-3})
    write_json(run / "sa" / SA / "config.json", {"seed": seed + 2, "fusion": "concat", "estimator": "lstm"})
    index = store.index.filter(pl.col("is_target") & (pl.col("split") == "test")).sort("sample_id", "slot")
    index = index.select(AGENT_COLUMNS)
    meta = {"seed": seed, "fake": True}
    rows: list[dict] = []
    traj = {"predictor": _traj(index, store, rng, 0.15)}
    write_predictions(run, "predictor", "default", index, *traj["predictor"], metadata=meta)
    for i, var in enumerate(SA_VARIANTS):
        noise = 0.25 if var == SA else 0.35 + 0.05 * i
        est = _est(*traj["predictor"], rng, noise)
        write_diagnostics(run, "sa", var, "predictor", "default", index, est, est.mean(1), est[:, -1], metadata=meta)
        pa = _per_agent(index, *traj["predictor"], est)
        if var == SA:
            rows += _metric_rows("I", "sa", var, pa, ("ade", "fde"), seed=seed)
            rows += _metric_rows("V", "sa", var, pa, [f"step{t}" for t in range(1, 7)], seed=seed)
            rows += _metric_rows("VI", "sa", var, pa, ("ade", "fde"), groups=True, seed=seed)
            if baselines:
                rows += _metric_rows("IV", "sa", var, pa, ("ade", "fde"), seed=seed)
        if var.endswith("-distance"):
            rows += _metric_rows("II", "sa", var, pa, ("ade", "fde"), seed=seed)
        if var.startswith("concat-lstm-"):
            rows += _metric_rows("III", "sa", var, pa, ("ade", "fde"), seed=seed)
    eff = [("predictor", 496202, 4.0), ("sa", 615645, 4.6)]
    plan = [("predictor", 496202, 2.5), ("sa", 615645, 3.0)]  # the same two through the inference plan
    if baselines:
        for pm in ("mu", "mc_dropout", "ensemble", "joint"):
            var = SA if pm == "joint" else "default"
            traj[pm] = _traj(index, store, rng, 0.18)
            write_predictions(run, pm, var, index, *traj[pm], metadata=meta)
        for m, (var, pm, pv, noise) in BASELINES.items():
            est = _est(*traj[pm], rng, noise)
            write_diagnostics(run, m, var, pm, pv, index, est, est.mean(1), est[:, -1], metadata=meta)
            rows += _metric_rows("I", m, var, _per_agent(index, *traj[pm], est), ("ade", "fde"), seed=seed)
        # the single-stage variant, as satp.eval.evaluate names it: sa / concat-lstm-distance-joint
        est = _est(*traj["joint"], rng, 0.3)
        write_diagnostics(run, "sa", JOINT, "joint", SA, index, est, est.mean(1), est[:, -1], metadata=meta)
        rows += _metric_rows("IV", "sa", JOINT, _per_agent(index, *traj["joint"], est), ("ade", "fde"), seed=seed)
        eff += [("mu_nmap", 572966, 6.1), ("mu_entropy", 572966, 6.1), ("mc_dropout", 496302, 19.9),
                ("ensemble", 2481510, 20.3), ("ae", 615545, 4.4)]
    msch = schemas.load("metrics")
    write_parquet(msch.conform(pl.DataFrame(rows, infer_schema_length=None)).to_arrow(), run / "metrics.parquet", metadata=meta)
    paths = ["eager"] * len(eff) + ["plan"] * len(plan)
    eff = eff + plan
    edf = pl.DataFrame({
        "method": [e[0] for e in eff], "path": paths, "params": [e[1] for e in eff],
        "ms_per_frame": [e[2] for e in eff], "ms_p90": [e[2] * 1.3 for e in eff], "device": ["cpu"] * len(eff),
        "threads": [2] * len(eff), "agents_per_frame": [7.25] * len(eff),
    })
    write_parquet(schemas.load("efficiency").conform(edf).to_arrow(), run / "efficiency.parquet", metadata=meta)
    return out

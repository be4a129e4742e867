"""Scenario slices of a run's agents and a cluster (per-track) bootstrap of SAS (numpy / polars).

:func:`slice_labels` gives every (sample_id, slot) agent of a windows folder
its labels: ``crossing`` and ``violation`` of its track (SinD
``vehicle_meta``, :mod:`satp.data.scenario`; null for agents without a vehicle
meta row: pedestrians, INTERACTION) and the window ``maneuver`` from its
ground-truth future (:func:`satp.data.scenario.window_maneuver`).

:func:`sas_cluster_bootstrap` is :func:`satp.eval.metrics.sas_bootstrap` with
clusters: whole tracks are resampled with replacement (the windows of one
track are strongly dependent, so resampling agents would understate the
uncertainty); every replicate has the agents of its drawn tracks, each as
many times as its track was drawn. The AUCOC of a weighted resample has the
closed form of :mod:`satp.eval.metrics` with the replicate's own size ``N_b``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from satp.contracts.layout import DataLayout
from satp.data.scenario import crossing_expr, violation_expr, window_maneuver

__all__ = ["sas_cluster_bootstrap", "slice_labels", "SLICE_KINDS"]

#: Slice kinds of the slices table, in report order ("all" = every agent).
SLICE_KINDS = ("all", "agent_group", "crossing", "violation", "maneuver")


def _group_starts(sorted_keys: np.ndarray) -> np.ndarray:
    return np.flatnonzero(np.r_[True, np.diff(sorted_keys) != 0])


def _weighted_aucoc(e_sorted: np.ndarray, w_sorted: np.ndarray, starts: np.ndarray, n_b: np.ndarray,
                    harm: np.ndarray, ch: np.ndarray) -> np.ndarray:
    """AUCOC (B,) of weighted resamples in score order: ``w_sorted`` (B, N) counts, replicate sizes ``n_b`` (B,)."""
    W = np.add.reduceat(w_sorted, starts, axis=1)
    S = np.add.reduceat(w_sorted * e_sorted[None, :], starts, axis=1)
    end = np.cumsum(W, axis=1)
    nb = n_b[:, None]
    q = (ch[nb - (end - W)] - ch[nb - end]) / np.maximum(W, 1)
    return (harm[n_b] * S.sum(axis=1) - (S * q).sum(axis=1)) / np.maximum(n_b, 1)


def sas_cluster_bootstrap(errors, scores, clusters, n_boot: int = 200, seed: int = 0,
                          level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of SAS resampling whole clusters (tracks) with replacement.

    ``errors``, ``scores`` (N,) finite; ``clusters`` (N,) labels (any dtype).
    Seeded ``numpy.random.default_rng(seed)``; replicates whose errors are all
    equal (SAS undefined) are dropped; ``(nan, nan)`` when none is left or
    ``n_boot <= 0``. Vectorised over replicates in chunks (~2**22 cells).
    """
    e = np.asarray(errors, dtype=np.float64)
    s = np.asarray(scores, dtype=np.float64)
    c = np.asarray(clusters)
    if e.ndim != 1 or s.shape != e.shape or c.shape != e.shape:
        raise ValueError(f"errors, scores, clusters: expected equal shapes (N,), got {e.shape}, {s.shape}, {c.shape}")
    if not (np.isfinite(e).all() and np.isfinite(s).all()):
        raise ValueError("errors, scores: non-finite values")
    n = e.size
    if n_boot <= 0 or n == 0:
        return float("nan"), float("nan")
    inv = np.unique(c, return_inverse=True)[1].reshape(n)
    C = int(inv.max()) + 1
    rng = np.random.default_rng(seed)
    o_s = np.argsort(-s, kind="stable")
    o_e = np.argsort(-e, kind="stable")
    g_s, g_e = _group_starts(s[o_s]), _group_starts(e[o_e])
    chunk = max(1, min(n_boot, (1 << 22) // max(n, C)))
    vals = []
    for lo in range(0, n_boot, chunk):  # per chunk of replicates
        b = min(chunk, n_boot - lo)
        draws = rng.integers(0, C, size=(b, C))
        cnt = np.zeros((b, C), dtype=np.int64)
        np.add.at(cnt, (np.repeat(np.arange(b), C), draws.ravel()), 1)
        w = cnt[:, inv]  # (b, N) copies of each agent
        n_b = w.sum(axis=1)
        top = int(n_b.max())
        harm = np.r_[0.0, np.cumsum(1.0 / np.arange(1, top + 1, dtype=np.float64))]
        ch = np.r_[0.0, np.cumsum(harm)]  # ch[m] = sum_{i<m} H(i), m = 0..top+1
        m = _weighted_aucoc(e[o_s], w[:, o_s], g_s, n_b, harm, ch)
        opt = _weighted_aucoc(e[o_e], w[:, o_e], g_e, n_b, harm, ch)
        rand = (w * e[None, :]).sum(axis=1) / n_b
        den = rand - opt
        ok = den > 1e-12 * np.maximum(np.abs(rand), 1e-300)
        vals.append(np.where(ok, (rand - m) / np.where(ok, den, 1.0), np.nan))
    v = np.concatenate(vals)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan"), float("nan")
    q = 100.0 * (1.0 - level) / 2.0
    lo_, hi_ = np.percentile(v, [q, 100.0 - q])
    return float(lo_), float(hi_)


def _vehicle_meta(data_dir: Path) -> pl.DataFrame | None:
    """(dataset, record, track_id, crossing, violation) of every vehicle-meta row; None when there is none."""
    root = data_dir / "vehicle_meta"
    files = sorted(root.glob("dataset=*/record=*/*.parquet"))
    if not files:
        return None
    parts = []
    for f in files:  # one file per record
        df = pl.read_parquet(f)
        ds, rec = f.parent.parent.name.split("=", 1)[1], f.parent.name.split("=", 1)[1]
        # runs ingested before the enums existed have only the stripped strings
        cross = pl.col("crossing") if "crossing" in df.columns else crossing_expr("cross_type")
        viol = pl.col("violation") if "violation" in df.columns else violation_expr("signal_violation_behavior")
        parts.append(df.select(pl.lit(ds).alias("dataset"), pl.lit(rec).alias("record"),
                               pl.col("track_id").cast(pl.String), cross.alias("crossing"), viol.alias("violation")))
    return pl.concat(parts).unique(["dataset", "record", "track_id"], keep="first", maintain_order=True)


def slice_labels(data_dir: str | Path | None, agents: pl.DataFrame) -> pl.DataFrame:
    """Labels of ``agents`` (columns dataset, record, track_id, sample_id, slot; any order), same row order.

    Adds ``crossing``, ``violation`` (null where the track has no vehicle-meta
    row) and ``maneuver`` (null when ``data_dir`` has no windows folder).
    """
    out = agents.select("dataset", "record", "track_id", "sample_id", "slot").with_row_index("__i")
    meta = _vehicle_meta(Path(data_dir)) if data_dir is not None else None
    if meta is not None:
        out = out.join(meta, on=["dataset", "record", "track_id"], how="left")
    else:
        out = out.with_columns(pl.lit(None, pl.String).alias("crossing"), pl.lit(None, pl.String).alias("violation"))
    wdir = DataLayout(data_dir).windows if data_dir is not None else None
    if wdir is not None and (wdir / "meta.json").exists() and out.height:
        from satp.contracts.window_store import WindowStore

        st = WindowStore(wdir)
        s = out["sample_id"].to_numpy().astype(np.int64)
        v = out["slot"].to_numpy().astype(np.int64)
        hist, fut = st.array("hist_xy"), st.array("fut_xy")
        order = np.argsort(s, kind="stable")  # memory maps read best in order
        p0 = np.empty((len(s), 2))
        fu = np.empty((len(s), fut.shape[2], 2))
        p0[order] = np.asarray(hist[s[order], :, -1, v[order]])
        fu[order] = np.asarray(fut[s[order], :, :, v[order]]).transpose(0, 2, 1)
        out = out.with_columns(pl.Series("maneuver", window_maneuver(p0, fu), dtype=pl.String))
    else:
        out = out.with_columns(pl.lit(None, pl.String).alias("maneuver"))
    return out.sort("__i").drop("__i")

"""Writers of the long-format ``predictions`` and ``diagnostics`` tables.

Both are one row per target agent and future step (schemas/predictions.json,
schemas/diagnostics.json), written atomically to
``RUN_DIR/predictions/<method>__<variant>.parquet`` and
``RUN_DIR/diagnostics/<method>__<variant>.parquet`` with provenance in the
Parquet key-value metadata.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from satp.contracts.layout import RunLayout
from satp.contracts import schemas
from satp.io import write_parquet

#: Per-agent columns every writer takes from the cache / windows index.
AGENT_COLUMNS = ("sample_id", "slot", "track_id", "dataset", "record", "agent_type", "agent_group", "split")


def table_path(run_dir: str | Path, kind: str, method: str, variant: str = "default") -> Path:
    """``RUN_DIR/<kind>/<method>__<variant>.parquet`` (kind: predictions or diagnostics)."""
    return RunLayout(run_dir).table(kind, method, variant)


def _long(index: pl.DataFrame, T: int) -> pl.DataFrame:
    """Repeat each agent row T times with step = 1..T (agent-major, step-minor)."""
    M = index.height
    rep = index.select(AGENT_COLUMNS).with_row_index("__r").select(pl.all().repeat_by(T).explode())
    return rep.with_columns(pl.Series("step", np.tile(np.arange(1, T + 1, dtype=np.int8), M))).drop("__r")


def agent_errors(err: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ADE and FDE (M,) of per-step errors ``err`` (M, T_f) metres, NaN at unobserved steps.

    ADE = the mean over the agent's observed steps; FDE = the error at the last step, NaN when
    that step is unobserved (the agent then has no FDE; the predictor's ``evaluate`` does the same).
    An unobserved step never counts as an error. Raises ValueError when an agent has no observed step.
    """
    err = np.asarray(err, dtype=np.float64)
    obs = ~np.isnan(err)
    none = np.flatnonzero(~obs.any(1))
    if len(none):
        raise ValueError(f"{len(none)} agent(s) without an observed future step (first row {none[0]}): "
                         "a target must be observed at one future step at least")
    return np.where(obs, err, 0.0).sum(1) / obs.sum(1), err[:, -1]


def write_predictions(
    run_dir: str | Path,
    method: str,
    variant: str,
    index: pl.DataFrame,
    pred_world: np.ndarray,
    gt_world: np.ndarray,
    metadata: dict | None = None,
) -> Path:
    """Write a method's predicted trajectories.

    Args:
        index: M agent rows with :data:`AGENT_COLUMNS`.
        pred_world, gt_world: (M, T_f, 2) world positions, metres; ``gt_world`` NaN where the
            future step is unobserved (``target_policy = "t0"``): gt, err (and fde at the last
            step) are null there and ade is the mean over the observed steps (:func:`agent_errors`).
    """
    pred = np.asarray(pred_world, dtype=np.float64)
    gt = np.asarray(gt_world, dtype=np.float64)
    M, T, _ = pred.shape
    if gt.shape != pred.shape or index.height != M:
        raise ValueError(f"predictions: index {index.height} rows, pred {pred.shape}, gt {gt.shape}")
    err = np.linalg.norm(pred - gt, axis=-1)  # (M, T), Eq. 1; NaN where unobserved
    ade, fde = agent_errors(err)

    def col(name: str, v: np.ndarray) -> pl.Series:
        return pl.Series(name, v.ravel()).fill_nan(None)

    df = _long(index, T).with_columns(
        pl.lit(method).alias("method"),
        pl.lit(variant).alias("variant"),
        pl.Series("pred_x", pred[..., 0].ravel()),
        pl.Series("pred_y", pred[..., 1].ravel()),
        col("gt_x", gt[..., 0]),
        col("gt_y", gt[..., 1]),
        col("err", err),
        pl.Series("ade", np.repeat(ade, T)),
        col("fde", np.repeat(fde, T)),
    )
    sch = schemas.load("predictions")
    df = sch.conform(df)
    sch.validate(df, source=f"predictions {method}/{variant}")
    path = table_path(run_dir, "predictions", method, variant)
    write_parquet(df.to_arrow(), path, metadata=metadata)
    return path


def write_diagnostics(
    run_dir: str | Path,
    method: str,
    variant: str,
    pred_method: str,
    pred_variant: str,
    index: pl.DataFrame,
    est: np.ndarray,
    score_ade: np.ndarray,
    score_fde: np.ndarray,
    metadata: dict | None = None,
    to: str | Path | None = None,
) -> Path:
    """Write a diagnostic method's output; return its path in ``run_dir``.

    Args:
        index: M agent rows with :data:`AGENT_COLUMNS`.
        est: (M, T_f) estimated error (or per-step score) at each future step.
        score_ade, score_fde: (M,) per-agent diagnostics used against ADE and FDE.
        to: write there instead (a commit's staged path, :meth:`satp.commit.Commit.path`); the returned path
            is still the table's place in ``run_dir``, where the commit puts it.
    """
    est = np.asarray(est, dtype=np.float64)
    M, T = est.shape
    score_ade = np.asarray(score_ade, dtype=np.float64).reshape(M)
    score_fde = np.asarray(score_fde, dtype=np.float64).reshape(M)
    if index.height != M:
        raise ValueError(f"diagnostics: index {index.height} rows, est {est.shape}")
    if not (np.isfinite(est).all() and np.isfinite(score_ade).all() and np.isfinite(score_fde).all()):
        raise ValueError(f"diagnostics {method}/{variant}: non-finite estimates")
    df = _long(index, T).with_columns(
        pl.lit(method).alias("method"),
        pl.lit(variant).alias("variant"),
        pl.lit(pred_method).alias("pred_method"),
        pl.lit(pred_variant).alias("pred_variant"),
        pl.Series("est", est.ravel()),
        pl.Series("score_ade", np.repeat(score_ade, T)),
        pl.Series("score_fde", np.repeat(score_fde, T)),
    )
    sch = schemas.load("diagnostics")
    df = sch.conform(df)
    sch.validate(df, source=f"diagnostics {method}/{variant}")
    path = table_path(run_dir, "diagnostics", method, variant)
    write_parquet(df.to_arrow(), Path(to) if to is not None else path, metadata=metadata)
    return path


def outputs_of(run_dir: str | Path, method: str = "predictor", variant: str | None = None) -> list[Path]:
    """The tables made from ``method``'s trajectories: predictions/<method>__*.parquet and every
    diagnostics table whose pred_method is ``method`` (they go when that model is replaced); ``variant``:
    only those of that trajectory variant (predictions/<method>__<variant>.parquet, pred_variant ``variant``:
    one seed's model of a multi-seed run is replaced alone)."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    run_dir = Path(run_dir)
    out = sorted((RunLayout(run_dir).predictions).glob(f"{method}__{variant or '*'}.parquet"))
    for p in sorted((RunLayout(run_dir).diagnostics).glob("*.parquet")):
        try:
            t = pq.read_table(p, columns=["pred_method"] if variant is None else ["pred_method", "pred_variant"])
        except Exception:  # unreadable: leave it to `satp evaluate` to report
            continue
        hit = pc.equal(t.column("pred_method"), method)
        if variant is not None:
            hit = pc.and_(hit, pc.equal(t.column("pred_variant"), variant))
        if pc.any(hit).as_py():
            out.append(p)
    return out

"""The targets a predictor must answer: every target agent of every window, as one table.

``target_table(DATA_DIR)`` (schema ``targets``, ``schemas/targets.json``) has one
row per target agent of every window of every split, in the stage-1 cache's
order (sample_id, then slot):

* key: ``dataset``, ``record``, ``track_id``, ``t0_ms`` (the ``tracks_2hz``
  time ``t`` of the last history step, integer milliseconds); also
  ``split``, ``sample_id``, ``slot``, ``agent_type``, ``agent_group``;
* the history in the record's world frame (metres): ``hist_x_k``,
  ``hist_y_k``, ``hist_mask_k`` for k = 1..T_h (k = T_h is t0; positions are
  null where the step is unobserved);
* ``n_future`` (T_f steps to predict, 1..T_f) and ``dt`` (s between steps).

No ground-truth future is in it. A predictor answers with one row per key and
future step (``satp import-predictions``, :mod:`satp.stages.imported`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from satp.contracts import schemas
from satp.contracts.layout import DataLayout
from satp.contracts.window_store import WindowStore
from satp.io import write_parquet

#: The columns that name one target agent of one window (the import key, without ``step``).
KEY = ("dataset", "record", "track_id", "t0_ms")


def hist_columns(T_h: int) -> list[str]:
    """hist_x_1, hist_y_1, hist_mask_1, ..., hist_mask_{T_h} (k = T_h is t0)."""
    return [f"hist_{c}_{k}" for k in range(1, T_h + 1) for c in ("x", "y", "mask")]


def target_rows(store: WindowStore) -> tuple[np.ndarray, np.ndarray]:
    """(sample_id (M,), slot (M,)) of every target agent, sorted by sample, then slot (the cache's order)."""
    s, v = np.nonzero(np.asarray(store.array("target")))
    return s.astype(np.int64), v.astype(np.int64)


def target_keys(store: WindowStore) -> pl.DataFrame:
    """The M target agents (cache order): sample_id, slot, dataset, record, track_id, t0_ms, split,
    agent_type, agent_group. Raises ValueError naming index.parquet when a target has no index row."""
    sid, slot = target_rows(store)
    keys = pl.DataFrame({"sample_id": sid, "slot": slot.astype(np.int16)})
    t0 = store.samples.select(pl.col("sample_id").cast(pl.Int64),
                              (pl.col("t0") * 1000).round().cast(pl.Int64).alias("t0_ms"))
    idx = store.index.select(pl.col("sample_id").cast(pl.Int64), pl.col("slot").cast(pl.Int16), "dataset", "record",
                             pl.col("track_id").cast(pl.String), "split", "agent_type", "agent_group")
    df = keys.join(idx, on=["sample_id", "slot"], how="left", maintain_order="left") \
        .join(t0, on="sample_id", how="left", maintain_order="left")
    bad = df.filter(pl.col("track_id").is_null() | pl.col("t0_ms").is_null())
    if bad.height:
        raise ValueError(f"{store.path / 'index.parquet'}: no row for target agents (sample_id, slot) "
                         f"{bad.select('sample_id', 'slot').head(5).rows()} (column track_id)")
    dup = df.select(pl.struct(list(KEY)).is_duplicated()).to_series()
    if dup.any():  # one track in two slots of a window: the import key would be ambiguous
        first = df.filter(dup).select(KEY).head(3).rows()
        raise ValueError(f"{store.path / 'index.parquet'}: {int(dup.sum())} target agents share a key "
                         f"({', '.join(KEY)}), first: {first}")
    return df.select("sample_id", "slot", *KEY, "split", "agent_type", "agent_group")


def target_table(data_dir: str | Path) -> pl.DataFrame:
    """Every target agent of DATA_DIR/windows with its world-frame history (module docstring)."""
    store = WindowStore(DataLayout(data_dir).windows)
    meta = store.meta
    T_h, T_f, hz = int(meta["history"]), int(meta["future"]), float(meta["hz"])
    keys = target_keys(store)
    sid, slot = keys["sample_id"].to_numpy(), keys["slot"].to_numpy().astype(np.int64)
    cols: dict[str, pl.Series] = {}
    chunk = 8192
    xs, ys, ms = [], [], []
    for s in range(0, len(sid), chunk):
        j = slice(s, s + chunk)
        h = np.asarray(store.array("hist_xy")[sid[j], :, :, slot[j]], dtype=np.float64)  # (n, 2, T_h)
        o = np.asarray(store.array("origin")[sid[j]], dtype=np.float64)  # (n, 2)
        m = np.asarray(store.array("features")[sid[j], 3, :, slot[j]]) > 0.5  # (n, T_h)
        xs.append(h[:, 0] + o[:, :1])
        ys.append(h[:, 1] + o[:, 1:])
        ms.append(m)
    x, y, m = (np.concatenate(a) if a else np.zeros((0, T_h)) for a in (xs, ys, ms))
    m = m.astype(bool)
    for k in range(T_h):
        cols[f"hist_x_{k + 1}"] = pl.Series(f"hist_x_{k + 1}", np.where(m[:, k], x[:, k], np.nan)).fill_nan(None)
        cols[f"hist_y_{k + 1}"] = pl.Series(f"hist_y_{k + 1}", np.where(m[:, k], y[:, k], np.nan)).fill_nan(None)
        cols[f"hist_mask_{k + 1}"] = pl.Series(f"hist_mask_{k + 1}", m[:, k])
    df = keys.with_columns(*(cols[c] for c in hist_columns(T_h)),
                           pl.lit(T_f, dtype=pl.Int8).alias("n_future"), pl.lit(1.0 / hz).alias("dt"))
    sch = schemas.load("targets")
    if T_h != 6:  # the schema documents the paper's 6 history steps; other lengths keep their own columns
        return df
    df = sch.conform(df)
    sch.validate(df, source=f"targets of {store.path}")
    return df


def export_targets(data_dir: str | Path, out: str | Path) -> dict:
    """Write :func:`target_table` to ``out`` (Parquet, or CSV when it ends in .csv), atomically.

    Returns {"path", "rows", "splits": {split: rows}}.
    """
    from satp.io import atomic_path

    df = target_table(data_dir)
    out = Path(out)
    if out.suffix.lower() == ".csv":
        with atomic_path(out) as tmp:
            df.write_csv(tmp)
    else:
        write_parquet(df.to_arrow(), out, metadata={"table": "targets"})
    counts = dict(df.group_by("split").len().sort("split").iter_rows())
    return {"path": str(out), "rows": df.height, "splits": counts}

"""The stage-1 cache that stage 2 reads: one row per target agent of every split.

``RUN_DIR/cache/`` (M cached target agents, T_h history and T_f future steps):

===================== ======== ============== ===========================================
file                  dtype    shape          meaning
===================== ======== ============== ===========================================
graph_features.npy    float32  (M, T_h, F)    predictor's graph feature of the agent
                                              (F = 64 for GRIP++), time-major
pred.npy              float32  (M, T_f, 2)    predicted positions relative to the agent's
                                              last observed position (m)
gt.npy                float32  (M, T_f, 2)    true future positions, same frame (m)
hist.npy              float32  (M, T_h, 2)    history positions, same frame (m)
err.npy               float32  (M, T_f)       Euclidean error per step (m, Eq. 1); NaN
                                              where the future step is unobserved
fut_mask.npy          bool     (M, T_f)       future step observed (the windows'
                                              fut_mask); gt and err are NaN where False.
                                              Only ``target_policy = "t0"`` windows have
                                              False steps; a cache without this file
                                              (older, or a writer with whole futures)
                                              reads as all True
index.parquet         -        M rows         row, sample_id, slot, track_id, dataset,
                                              record, agent_type, agent_group, split
meta.json             -        -              predictor checkpoint hash, shapes, dtypes
===================== ======== ============== ===========================================

Arrays are memory-mapped on read, so stage 2 never loads everything at once.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import torch
from torch.utils.data import Dataset

from satp.io import atomic_path, write_json
from satp.contracts.window_store import MemmapFolder

CACHE_ARRAYS = ("graph_features", "pred", "gt", "hist", "err")
FUT_MASK = "fut_mask"


def write_cache(out_dir: str | Path, arrays: dict[str, np.ndarray], index: pl.DataFrame, meta: dict) -> Path:
    """Write a complete cache folder atomically. ``index`` rows align with the arrays' first axis.

    ``arrays``: the float :data:`CACHE_ARRAYS` and optionally :data:`FUT_MASK` (bool (M, T_f));
    without it every future step is observed, and ``err`` must then be finite.
    """
    out_dir = Path(out_dir)
    sizes = {k: len(v) for k, v in arrays.items()}
    if set(arrays) - {FUT_MASK} != set(CACHE_ARRAYS) or len(set(sizes.values()) | {index.height}) != 1:
        raise ValueError(f"cache arrays must be {CACHE_ARRAYS} (and optionally {FUT_MASK}) with {index.height} "
                         f"rows, got {sizes}")
    err = np.asarray(arrays["err"])
    seen = np.asarray(arrays.get(FUT_MASK, np.ones(err.shape, bool)), dtype=bool)
    if seen.shape != err.shape or not np.array_equal(np.isfinite(err), seen):
        raise ValueError(f"cache: err must be finite exactly where {FUT_MASK} is True (err {err.shape}, "
                         f"{FUT_MASK} {seen.shape})")
    with atomic_path(out_dir) as tmp:
        tmp.mkdir(parents=True)
        for name in CACHE_ARRAYS:
            np.save(tmp / f"{name}.npy", np.ascontiguousarray(arrays[name], dtype=np.float32))
        if FUT_MASK in arrays:
            np.save(tmp / f"{FUT_MASK}.npy", np.ascontiguousarray(seen))
        index.write_parquet(tmp / "index.parquet", compression="zstd")
        write_json(tmp / "meta.json", meta)
    return out_dir


class CacheStore(MemmapFolder):
    """Memory-mapped reader of a cache folder."""

    missing_hint = "a predictor cache; run `satp cache RUN_DIR`"

    def rows(self, split: str | None = None) -> np.ndarray:
        idx = self.index
        if split is not None:
            idx = idx.filter(pl.col("split") == split)
        return idx["row"].to_numpy()

    def __len__(self) -> int:
        return int(self.array("err").shape[0])

    def fut_mask(self, rows: np.ndarray | None = None) -> np.ndarray:
        """(M, T_f) bool: future step observed, of ``rows`` (all when None); all True for a cache
        without ``fut_mask.npy``."""
        if (self.path / f"{FUT_MASK}.npy").exists():
            m = self.array(FUT_MASK)
            return np.asarray(m if rows is None else m[np.asarray(rows)], dtype=bool)
        n = len(self) if rows is None else len(np.asarray(rows))
        return np.ones((n, int(self.array("err").shape[1])), bool)


class CacheDataset(Dataset):
    """Rows of a cache as tensors: graph_features (T_h, F), pred (T_f, 2), gt, hist, err, row."""

    def __init__(self, store: CacheStore | str | Path, rows: np.ndarray | None = None, split: str | None = None):
        self.store = store if isinstance(store, CacheStore) else CacheStore(store)
        self.rows = np.asarray(rows if rows is not None else self.store.rows(split), dtype=np.int64)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        r = int(self.rows[i])
        out = {k: torch.from_numpy(np.array(self.store.array(k)[r])) for k in CACHE_ARRAYS}
        out["row"] = torch.tensor(r, dtype=torch.int64)
        return out

"""On-disk format of the window samples (the torch ``Dataset`` over it is
:class:`satp.engine.batches.WindowsDataset`; this module imports no torch).

``DATA_DIR/windows/`` holds one ``.npy`` file per array, each with the sample
axis first, read with ``numpy.load(mmap_mode='r')``: a sample is a slice of a
memory map, so a ``Dataset`` reads one sample without loading the set, and
``DataLoader`` workers each map the same files (page cache shared, nothing
pickled). Plain ``.npy`` is chosen over Arrow or safetensors shards because the
arrays are dense and fixed-shape, numpy memory-maps them natively, and any tool
reads them.

Arrays (S samples, T_h history steps, T_f future steps, V agent slots):

============== ======== =================== ==================================================
file           dtype    shape               meaning
============== ======== =================== ==================================================
features.npy   float32  (S, 4, T_h, V)      model input: dx, dy (m per 0.5 s step, 0 at the first
                                            step or next to an unobserved step), heading (rad,
                                            from the track or atan2 of the velocity), mask (1 =
                                            observed at that step)
hist_xy.npy    float64  (S, 2, T_h, V)      history positions relative to ``origin`` (m), 0 where
                                            unobserved
fut_xy.npy     float64  (S, 2, T_f, V)      future positions relative to ``origin`` (m), 0 where
                                            unobserved
fut_mask.npy   bool     (S, T_f, V)         future position observed
present.npy    bool     (S, V)              agent observed at t0 (the slot is occupied)
target.npy     bool     (S, V)              a prediction target (history at t0 and whole future
                                            observed, or as configured)
origin.npy     float64  (S, 2)              world position (m) of the sample's reference point
group.npy      int8     (S, V)              index into ``satp.contracts.agents.AGENT_GROUPS``, -1 = empty
============== ======== =================== ==================================================

World metres of a relative position p are ``origin + p``. Beside them:
``index.parquet`` (schema ``windows_index``: one row per sample and occupied
slot), ``samples.parquet`` (one row per sample: sample_id, dataset, location,
record, t0, split, n_agents, n_targets, n_dropped), ``meta.json`` (history,
future, hz, max_agents, neighbor_radius, max_hop, channels, counts) and
``manifest.json``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl

from satp.io import atomic_path, write_json

ARRAYS = ("features", "hist_xy", "fut_xy", "fut_mask", "present", "target", "origin", "group")
DTYPES = {
    "features": np.float32,
    "hist_xy": np.float64,
    "fut_xy": np.float64,
    "fut_mask": np.bool_,
    "present": np.bool_,
    "target": np.bool_,
    "origin": np.float64,
    "group": np.int8,
}
CHANNELS = ("dx", "dy", "heading", "mask")


def write_windows(
    out_dir: str | Path,
    arrays: dict[str, np.ndarray],
    index: pl.DataFrame,
    samples: pl.DataFrame,
    meta: dict,
    manifest: dict | None = None,
) -> Path:
    """Write a complete windows folder atomically (temp folder, then rename).

    ``arrays`` must hold every name in :data:`ARRAYS` with the dtypes above.
    """
    out_dir = Path(out_dir)
    n = {k: len(v) for k, v in arrays.items()}
    if set(arrays) != set(ARRAYS) or len(set(n.values())) != 1:
        raise ValueError(f"windows arrays must be {ARRAYS} with one sample count, got {n}")
    with atomic_path(out_dir) as tmp:
        tmp.mkdir(parents=True)
        for name in ARRAYS:
            np.save(tmp / f"{name}.npy", np.ascontiguousarray(arrays[name], dtype=DTYPES[name]))
        index.write_parquet(tmp / "index.parquet", compression="zstd")
        samples.write_parquet(tmp / "samples.parquet", compression="zstd")
        write_json(tmp / "meta.json", meta)
        if manifest is not None:
            write_json(tmp / "manifest.json", manifest)
    return out_dir


class MemmapFolder:
    """A folder of ``<name>.npy`` arrays (memory-mapped on first use), ``meta.json`` and ``index.parquet``.

    Pickles as its path only, so DataLoader workers re-open the maps themselves.
    """

    missing_hint = "a satp array folder"

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not (self.path / "meta.json").exists():
            raise FileNotFoundError(f"{self.path}: not {self.missing_hint} (no meta.json)")
        self.meta = json.loads((self.path / "meta.json").read_text())
        self._arrays: dict[str, np.ndarray] = {}

    @staticmethod
    def exists(path: str | Path) -> bool:
        """True when ``path`` holds such a folder (its meta.json: the writers swap the whole folder in at once)."""
        return (Path(path) / "meta.json").exists()

    def array(self, name: str) -> np.ndarray:
        if name not in self._arrays:
            self._arrays[name] = np.load(self.path / f"{name}.npy", mmap_mode="r")
        return self._arrays[name]

    @property
    def index(self) -> pl.DataFrame:
        return pl.read_parquet(self.path / "index.parquet")

    def __getstate__(self):
        return {"path": self.path, "meta": self.meta, "_arrays": {}}


class WindowStore(MemmapFolder):
    """Memory-mapped access to a windows folder."""

    missing_hint = "a windows folder; run `satp build-windows`"

    def __len__(self) -> int:
        return int(self.array("origin").shape[0])

    @property
    def samples(self) -> pl.DataFrame:
        return pl.read_parquet(self.path / "samples.parquet")

    def sample_ids(self, split: str | None = None) -> np.ndarray:
        s = self.samples
        if split is not None:
            s = s.filter(pl.col("split") == split)
        return s["sample_id"].to_numpy()

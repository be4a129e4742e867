"""Helpers for the windows tests: write small schema-conformant tracks_2hz tables."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from satp.contracts import schemas
from satp.contracts.agents import TYPE_TO_GROUP
from satp.io import write_parquet
from satp.contracts.tables import partition_path


def agent_rows(track_id: str, frames, x, y, vx=None, vy=None, heading=None, agent_type: str = "car",
               hz: float = 2.0, location: str = "loc", dataset: str = "sind", record: str = "r0") -> pl.DataFrame:
    """Rows of one agent on the 2 Hz grid (frame = k, t = k / hz)."""
    frames = np.asarray(frames, dtype=np.int64)
    n = len(frames)

    def col(v):
        if v is None:
            return pl.Series([None] * n, dtype=pl.Float64)
        return pl.Series(np.broadcast_to(np.asarray(v, dtype=np.float64), (n,)).copy())

    return pl.DataFrame({
        "dataset": [dataset] * n, "location": [location] * n, "record": [record] * n,
        "track_id": [track_id] * n, "agent_type": [agent_type] * n, "raw_agent_type": [agent_type] * n,
        "agent_group": [TYPE_TO_GROUP[agent_type]] * n, "frame": frames, "t": frames / hz,
        "x": np.asarray(x, dtype=np.float64) * np.ones(n), "y": np.asarray(y, dtype=np.float64) * np.ones(n),
        "vx": col(vx), "vy": col(vy), "heading": col(heading),
        "length": pl.Series([4.5] * n), "width": pl.Series([1.8] * n),
    })


def write_record(data_dir: Path, df: pl.DataFrame, dataset: str = "sind", record: str = "r0") -> Path:
    """Write one record's rows to DATA_DIR/tracks_2hz/dataset=<d>/record=<r>/part-0.parquet."""
    sch = schemas.load("tracks")
    df = sch.conform(df, exclude_partitions=True)
    sch.validate(df, exclude_partitions=True)
    path = partition_path(Path(data_dir) / "tracks_2hz", dataset=dataset, record=record)
    write_parquet(df.to_arrow(), path)
    return path


def random_record(rng: np.random.Generator, n_agents: int, n_frames: int, record: str = "r0",
                  dataset: str = "sind", p_gap: float = 0.1, scale: float = 40.0) -> pl.DataFrame:
    """Random-walk agents with random entry/exit frames and random single-frame gaps."""
    parts = []
    types = ["car", "pedestrian", "bicycle", "bus", "truck"]
    for a in range(n_agents):
        start = int(rng.integers(0, max(1, n_frames - 3)))
        end = int(rng.integers(start + 1, n_frames + 1))
        fr = np.arange(start, end)
        fr = fr[rng.random(len(fr)) >= p_gap] if len(fr) > 2 else fr
        if not len(fr):
            continue
        steps = rng.normal(0, 1.0, size=(len(fr), 2))
        pos = rng.uniform(-scale, scale, size=2) + np.cumsum(steps, 0)
        vel = rng.normal(0, 3, size=(len(fr), 2))
        head = rng.uniform(-np.pi, np.pi, size=len(fr)) if a % 3 else None
        parts.append(agent_rows(f"T{a}", fr, pos[:, 0], pos[:, 1], vel[:, 0], vel[:, 1], head,
                                agent_type=types[a % len(types)], dataset=dataset, record=record))
    return pl.concat(parts)

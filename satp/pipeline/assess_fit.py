"""Does a recording fit a trained run? The checks ``satp assess`` makes before the models see it.

Each check raises ``ValueError`` with one line naming what does not fit (the CLI prints it as
``error: ...``, exit code 2):

* :func:`check_frame_rate`: the raw samples are at most ``resample.max_gap`` apart (else the
  run's grid cannot be filled) and timestamps are in milliseconds;
* :func:`check_length`: some agent is observed long enough for one window (history + future);
* :func:`check_scale`: the coordinates are in the run's metres. Windows are translation-normalised,
  so what is compared is the scale of motion, the 95th percentile of an agent's movement per grid
  step (:func:`windows_scale`), against the run's training windows (:func:`reference_scale`),
  accepted within 1/:data:`SCALE_FACTOR` to :data:`SCALE_FACTOR` times.

:func:`ingest_notes` lists what the ingest report says the new data lacks.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from satp.contracts.layout import DataLayout, RunLayout
from satp.io import read_json

SCALE_FACTOR = 20.0  # accepted ratio of motion scales (new / training), either way
SCALE_ROWS = 100_000  # training cache rows sampled for the reference scale


def check_frame_rate(data_dir: Path, hz: float, max_gap: float, raw: Path) -> dict:
    """The raw recording's sampling step (median over every track's consecutive samples, s) fits the grid.

    Returns {raw_step_s, raw_hz, grid_hz, max_gap_s}; raises ValueError when the step is longer than
    ``max_gap`` (the resampler would drop the grid points between samples) or shorter than 1 ms.
    """
    from satp.contracts.tables import scan

    try:
        lf = scan(DataLayout(data_dir).tracks)
    except FileNotFoundError:
        lf = None
    if lf is None or not lf.select(pl.len()).collect().item():
        raise ValueError(f"{raw}: no track rows were ingested ({_rejections(data_dir)}; see "
                         f"{DataLayout(data_dir).ingest_report})")
    dt = (lf.sort("record", "track_id", "t").select(pl.col("t").diff().over("record", "track_id").alias("dt"))
          .filter(pl.col("dt") > 0).select(pl.col("dt").median(), pl.len()).collect())
    step, n = dt.row(0)
    if not n or step is None:
        raise ValueError(f"{raw}: no track has two samples, so there is nothing to resample")
    res = {"raw_step_s": round(float(step), 6), "raw_hz": round(1.0 / float(step), 3), "grid_hz": hz,
           "max_gap_s": max_gap}
    if step > max_gap + 1e-9:
        raise ValueError(f"{raw}: recorded at {1 / step:.3g} Hz (median {step:.3f} s between a track's samples), "
                         f"which cannot be resampled to the run's {hz:g} Hz grid: it interpolates only across gaps "
                         f"of at most {max_gap:g} s (resample.max_gap); --set resample.max_gap={step:.3g} would "
                         "interpolate across them")
    if step < 1e-3:
        raise ValueError(f"{raw}: timestamps imply {1 / step:.3g} Hz (median {step * 1e3:.3g} ms between a track's "
                         "samples); is timestamp_ms really in milliseconds?")
    return res


def _rejections(data_dir: Path) -> str:
    """'N rows read, M rejected (reason: count, ...)' from DATA_DIR/ingest_report.json."""
    path = DataLayout(data_dir).ingest_report
    if not path.exists():
        return "no ingest report"
    files = read_json(path).get("files", {}).values()
    reasons: dict[str, int] = {}
    for f in files:
        for k, n in f.get("reasons", {}).items():
            reasons[k] = reasons.get(k, 0) + int(n)
    top = ", ".join(f"{k}: {n}" for k, n in sorted(reasons.items(), key=lambda kv: -kv[1])[:3])
    return (f"{sum(int(f.get('rows_read', 0)) for f in files)} rows read, "
            f"{sum(int(f.get('rows_rejected', 0)) for f in files)} rejected" + (f" ({top})" if top else ""))


def longest_track(data_dir: Path) -> int:
    """Most consecutive grid frames any track of DATA_DIR/tracks_2hz is observed at."""
    from satp.contracts.tables import scan

    try:
        lf = scan(DataLayout(data_dir).tracks_2hz)
    except FileNotFoundError:
        return 0
    g = ("record", "track_id")
    runs = (lf.select(*g, "frame").sort(*g, "frame")
            .with_columns((pl.col("frame").diff().over(g) != 1).fill_null(True).alias("new"))
            .with_columns(pl.col("new").cum_sum().over(g).alias("run"))
            .group_by(*g, "run").len().select(pl.col("len").max()).collect())
    return int(runs.item() or 0)


def _window_need(w: dict) -> int:
    """Consecutive frames one target agent needs (policy full: history + future; t0: t0 and one future frame)."""
    return w["history"] + w["future"] if w["target_policy"] == "full" else 2


def check_length(data_dir: Path, w: dict, hz: float, raw: Path, targets: int | None = None) -> int:
    """Raise ValueError when no agent is observed long enough for one window; return the longest track (frames)."""
    longest, need = longest_track(data_dir), _window_need(w)
    span = f"{w['history']} history frames incl. t0 + {w['future']} future frames at {hz:g} Hz"
    if longest < need:
        raise ValueError(f"{raw}: no agent is observed long enough for one window: the run's windows need an agent "
                         f"at {need} consecutive grid frames ({span}, {(need - 1) / hz:g} s) and the longest track "
                         f"here has {longest} ({max(longest - 1, 0) / hz:g} s)")
    if targets == 0:
        raise ValueError(f"{raw}: no window fits: the longest track has {longest} consecutive frames at {hz:g} Hz "
                         f"({span} needed), but no window start (every {w['stride']} frames, windows.stride) "
                         "falls inside it; try --set windows.stride=1")
    return longest


def motion_scale(hist: np.ndarray, fut: np.ndarray, hmask: np.ndarray | None = None,
                 fmask: np.ndarray | None = None) -> np.ndarray:
    """Lengths (m) of the observed per-grid-step movements of agents: hist (M, T_h, 2), fut (M, T_f, 2)."""
    xy = np.concatenate([hist, fut], 1)
    d = np.linalg.norm(np.diff(xy, axis=1), axis=-1)
    if hmask is None:
        return d.ravel()
    m = np.concatenate([hmask, fmask], 1)
    return d[m[:, 1:] & m[:, :-1]]


def reference_scale(run_dir: Path) -> float | None:
    """95th percentile (m) of the movement per grid step of the run's training agents (RUN/cache, split train)."""
    from satp.contracts.cache_store import CacheStore

    if not CacheStore.exists(RunLayout(run_dir).cache):
        return None
    store = CacheStore(RunLayout(run_dir).cache)
    rows = store.rows("train")
    if not len(rows):
        return None
    rows = rows[np.linspace(0, len(rows) - 1, min(len(rows), SCALE_ROWS)).astype(np.int64)]
    d = motion_scale(np.asarray(store.array("hist")[rows]), np.asarray(store.array("gt")[rows]))
    return float(np.percentile(d, 95))


def windows_scale(windows_dir: Path, chunk: int = 1024) -> float:
    """95th percentile (m) of the movement per grid step of the target agents of a windows folder."""
    from satp.contracts.window_store import WindowStore

    store = WindowStore(windows_dir)
    a, parts = store.array, []
    for s in range(0, len(store), chunk):
        sl = slice(s, s + chunk)
        t = np.asarray(a("target")[sl])
        hist = np.asarray(a("hist_xy")[sl]).transpose(0, 3, 2, 1)[t]
        fut = np.asarray(a("fut_xy")[sl]).transpose(0, 3, 2, 1)[t]
        hm = np.asarray(a("features")[sl][:, 3]).transpose(0, 2, 1)[t] > 0.5
        fm = np.asarray(a("fut_mask")[sl]).transpose(0, 2, 1)[t]
        parts.append(motion_scale(hist, fut, hm, fm))
    d = np.concatenate(parts) if parts else np.zeros(0)
    return float(np.percentile(d, 95)) if d.size else 0.0


def check_scale(new: float, ref: float | None, hz: float, raw: Path) -> dict:
    """Raise ValueError when the new data's motion scale is outside 1/SCALE_FACTOR..SCALE_FACTOR of the run's."""
    res = {"step_p95_m": round(new, 6), "train_step_p95_m": None if ref is None else round(ref, 6),
           "accepted_ratio": [1 / SCALE_FACTOR, SCALE_FACTOR]}
    if ref is None or ref <= 0:
        res["note"] = "no reference: the run has no cache of its training windows"
        return res
    ratio = new / ref
    res["ratio"] = round(ratio, 6)
    if not (1 / SCALE_FACTOR <= ratio <= SCALE_FACTOR):
        raise ValueError(f"{raw}: coordinates do not look like the run's metres: the 95th percentile of an agent's "
                         f"movement per {1 / hz:g} s grid step is {new:.4g} here against {ref:.4g} m in the run's "
                         f"training windows (ratio {ratio:.3g}, accepted {1 / SCALE_FACTOR:g} to {SCALE_FACTOR:g}); "
                         "is the recording in another unit (cm, pixels, degrees)?")
    return res


def ingest_notes(data_dir: Path) -> list[str]:
    """What the ingest report says the new data lacks: missing optional columns and agent types set to unknown."""
    rep = read_json(DataLayout(data_dir).ingest_report)
    notes = []
    for key, f in sorted(rep.get("files", {}).items()):
        if f.get("missing_optional_columns"):
            cols = ", ".join(f["missing_optional_columns"])
            unk = " (assessed as agent_type = unknown)" if "agent_type" in f["missing_optional_columns"] else ""
            notes.append(f"{key}: missing optional column(s) {cols}{unk}")
        elif f.get("reasons", {}).get("unknown_agent_type"):
            notes.append(f"{key}: {f['reasons']['unknown_agent_type']} row(s) with an unknown agent type "
                         "(assessed as agent_type = unknown)")
    for key, r in sorted(rep.get("records", {}).items()):
        if r.get("skipped"):
            notes.append(f"{key}: skipped by ingest ({r.get('error') or 'see the ingest report'})")
        if r.get("missing"):
            notes.append(f"{key}: missing {', '.join(r['missing'])}")
    return notes


__all__ = ["check_frame_rate", "check_length", "check_scale", "motion_scale", "reference_scale", "windows_scale",
           "longest_track", "ingest_notes", "SCALE_FACTOR"]

"""Benchmark of ``satp build-windows`` on a synthetic SinD-size load (not a test).

Generates 23 records x 15 min of 2 Hz random-walk tracks directly in the
``tracks_2hz`` schema (~50 agents present per frame, ~600 tracks per record,
like SinD), then runs ``satp build-windows`` in a subprocess and prints its
wall time, samples/s and peak RSS (``getrusage(RUSAGE_CHILDREN)``), and on one
record the time of a straightforward per-frame Python loop (the way GRIP's
``data_process.py`` builds its windows: for each frame, for each agent, for
each window step, a dictionary lookup) against ``build_windows`` on the same
record, in the same run. Targets: whole load <= 60 s, peak <= 4 GB, >= 20x.

With ``--source synth`` the load is made by ``satp.data.synth`` (SinD-layout CSVs at
10 Hz) -> ``satp.data.ingest`` -> ``satp.data.resample`` instead (slower to set up).

Usage: .venv/bin/python benchmarks/bench_windows.py [--records 23] [--minutes 15] [--agents 50]
       [--source randomwalk|synth] [--density 2.5]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import polars as pl

from satp.contracts import schemas
from satp.contracts.agents import TYPE_TO_GROUP
from satp.io import write_parquet
from satp.contracts.tables import partition_path
from satp.contracts.window_store import WindowStore
from satp.data import windows as W
from satp.data.windows import build_windows

HZ = 2.0
TYPES = np.array(["car", "car", "car", "pedestrian", "bicycle", "motorcycle", "bus", "truck", "tricycle"])


def synth_record(rng: np.random.Generator, record: str, n_frames: int, n_present: int) -> pl.DataFrame:
    """Random-walk tracks of 30-120 s; arrivals sized so ~n_present agents are present per frame."""
    mean_dur = 150  # frames (75 s)
    n_tracks = int(n_present * (n_frames + mean_dur) / mean_dur)
    dur = rng.integers(60, 241, size=n_tracks)
    start = rng.integers(-dur, n_frames)
    lo, hi = np.maximum(start, 0), np.minimum(start + dur, n_frames)
    keep = hi > lo
    lo, hi = lo[keep], hi[keep]
    n = hi - lo
    tr = np.repeat(np.arange(len(n)), n)
    off = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    frame = lo[tr] + off
    speed = rng.uniform(0.5, 10.0, size=len(n))[tr]
    yaw = rng.uniform(-np.pi, np.pi, size=len(n))[tr] + np.cumsum(rng.normal(0, 0.05, size=len(tr)))
    vx, vy = speed * np.cos(yaw), speed * np.sin(yaw)
    p0 = rng.uniform(-40, 40, size=(len(n), 2))
    # cumulative positions within each track (reset at each track start)
    cx, cy = np.cumsum(vx / HZ), np.cumsum(vy / HZ)
    first = np.cumsum(n) - n
    x = p0[tr, 0] + cx - (cx[first] - vx[first] / HZ)[tr]
    y = p0[tr, 1] + cy - (cy[first] - vy[first] / HZ)[tr]
    atype = TYPES[rng.integers(0, len(TYPES), size=len(n))][tr]
    heading = np.where(atype == "pedestrian", np.nan, yaw)
    return pl.DataFrame({
        "location": "synth", "track_id": pl.Series(tr.astype(str)), "agent_type": atype, "raw_agent_type": atype,
        "agent_group": pl.Series(atype).replace_strict(TYPE_TO_GROUP), "frame": frame.astype(np.int64),
        "t": frame / HZ, "x": x, "y": y, "vx": vx, "vy": vy, "heading": pl.Series(heading).fill_nan(None),
        "length": 4.5, "width": 1.8,
    })


def write_load(data_dir: Path, records: int, minutes: float, agents: int, seed: int = 0) -> int:
    rng = np.random.default_rng(seed)
    sch = schemas.load("tracks")
    rows = 0
    for r in range(records):
        df = sch.conform(synth_record(rng, f"{r:02d}", int(minutes * 60 * HZ), agents), exclude_partitions=True)
        write_parquet(df.to_arrow(), partition_path(data_dir / "tracks_2hz", dataset="sind", record=f"{r:02d}"))
        rows += df.height
    return rows


def write_synth_load(work: Path, records: int, minutes: float, density: float, seed: int = 0) -> Path:
    """satp.data.synth SinD-layout CSVs -> satp.data.ingest -> satp.data.resample; returns the record-00 equivalent's DATA_DIR."""
    from satp.data.ingest import ingest_sind
    from satp.data.resample import resample
    from satp.data.synth import synth_sind

    synth_sind(work / "raw", records=records, minutes=minutes, seed=seed, density=density)
    ingest_sind(work / "raw", work / "data")
    resample(work / "data")
    return work / "data"


def loop_windows(path: Path, history: int = 6, future: int = 6, V: int = 120) -> dict[str, np.ndarray]:
    """GRIP-style reference: per frame, per agent, per step Python loops over a dict of rows."""
    df = pl.read_parquet(path)
    by_frame: dict[int, dict[str, tuple]] = {}
    for tid, k, x, y, vx, vy, h in df.select("track_id", "frame", "x", "y", "vx", "vy", "heading").iter_rows():
        h = math.atan2(math.sin(h), math.cos(h)) if h is not None else math.atan2(vy, vx)
        by_frame.setdefault(k, {})[tid] = (x, y, h)
    k_min, k_max = min(by_frame), max(by_frame)
    feats, hists, futs, origins = [], [], [], []
    for k0 in range(k_min + history - 1, k_max - future + 1):
        now = by_frame.get(k0, {})
        if not now:
            continue
        cx = sum(p[0] for p in now.values()) / len(now)
        cy = sum(p[1] for p in now.values()) / len(now)
        ids = sorted(now, key=lambda a: (now[a][0] - cx) ** 2 + (now[a][1] - cy) ** 2)[:V]
        ox = sum(now[a][0] for a in ids) / len(ids)
        oy = sum(now[a][1] for a in ids) / len(ids)
        feat = np.zeros((4, history, V), np.float32)
        hist = np.zeros((2, history, V))
        fut = np.zeros((2, future, V))
        for v, a in enumerate(ids):
            prev = None
            for i, k in enumerate(range(k0 - history + 1, k0 + future + 1)):
                p = by_frame.get(k, {}).get(a)
                if p is None:
                    prev = None
                    continue
                rx, ry = p[0] - ox, p[1] - oy
                if i < history:
                    hist[:, i, v] = rx, ry
                    feat[2, i, v], feat[3, i, v] = p[2], 1.0
                    if prev is not None:
                        feat[0, i, v], feat[1, i, v] = rx - prev[0], ry - prev[1]
                    prev = (rx, ry)
                else:
                    fut[:, i - history, v] = rx, ry
        feats.append(feat)
        hists.append(hist)
        futs.append(fut)
        origins.append((ox, oy))
    return {"features": np.stack(feats), "hist_xy": np.stack(hists), "fut_xy": np.stack(futs),
            "origin": np.array(origins)}


def grip_windows(path: Path, history: int = 6, future: int = 6, V: int = 120) -> dict[str, np.ndarray]:
    """A port of GRIP's ``data_process.py`` (``process_data`` per frame): per t0, per window frame, a dict
    comprehension over the frame's objects and one ``np.array`` per frame; dx/dy from position differences
    afterwards, as GRIP's ``preprocess_data``. GRIP's per-sample neighbour matrix (cdist) is left out, since
    build_windows rebuilds the graph at load time. Slots: visible objects in ``now_dict`` order (GRIP)."""
    df = pl.read_parquet(path)
    now_dict: dict[int, dict[str, np.ndarray]] = {}
    for tid, k, x, y, vx, vy, h in df.select("track_id", "frame", "x", "y", "vx", "vy", "heading").iter_rows():
        h = math.atan2(math.sin(h), math.cos(h)) if h is not None else math.atan2(vy, vx)
        now_dict.setdefault(k, {})[tid] = np.array([x, y, h])
    k_min, k_max = min(now_dict), max(now_dict)
    feats, hists, futs, origins = [], [], [], []
    for k0 in range(k_min + history - 1, k_max - future + 1):
        if not now_dict.get(k0):
            continue
        visible = list(now_dict[k0].keys())[:V]
        value = np.array(list(now_dict[k0].values()))
        mean_xy = np.zeros(3)
        mean_xy[:2] = value[: len(visible), :2].mean(0)
        frames = []
        for k in range(k0 - history + 1, k0 + future + 1):
            fd = {o: list(f - mean_xy) + [1] for o, f in now_dict.get(k, {}).items() if o in visible}
            frames.append(np.array([fd.get(o, np.zeros(4)) for o in visible]))
        obj = np.zeros((V, history + future, 4))
        obj[: len(visible)] = np.transpose(np.array(frames), (1, 0, 2))
        data = obj.transpose(2, 1, 0)  # (4, T, V): x, y, heading, mask
        feat = np.zeros((4, history, V), np.float32)
        m = data[3, :history]
        feat[:2, 1:] = (data[:2, 1:history] - data[:2, : history - 1]) * (m[1:] * m[:-1])
        feat[2], feat[3] = data[2, :history], m
        feats.append(feat)
        hists.append(data[:2, :history])
        futs.append(data[:2, history:])
        origins.append(mean_xy[:2])
    return {"features": np.stack(feats), "hist_xy": np.stack(hists), "fut_xy": np.stack(futs),
            "origin": np.array(origins)}


def core_windows(path: Path) -> dict[str, np.ndarray]:
    """The vectorised per-record work of build_windows without hashing and file writes."""
    df = W.read_record(path)
    d = W.densify(df, "sind", "00", 120, W.infer_hz(df, path), path)
    fr0 = W.t0_frames(d.n_frames, d.n_present, 6, 6, 1)
    arrays = W.gather(d, fr0, 6, 6, "full")
    W._index_rows(d, arrays, fr0, 0, "train")
    return arrays


def best_of(n: int, f) -> float:
    times = []
    for _ in range(n):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--records", type=int, default=23)
    ap.add_argument("--minutes", type=float, default=15.0)
    ap.add_argument("--agents", type=int, default=50, help="agents present per frame (mean)")
    ap.add_argument("--source", choices=["randomwalk", "synth"], default="randomwalk",
                    help="randomwalk: tracks_2hz written directly; synth: satp.data.synth CSVs -> ingest -> resample")
    ap.add_argument("--density", type=float, default=2.5, help="synth: x Tianjin arrival rates")
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temp folder, removed)")
    args = ap.parse_args()
    work = args.out or Path(tempfile.mkdtemp(prefix="bench_windows_"))
    data = work / "data"
    try:
        t = time.perf_counter()
        if args.source == "synth":
            write_synth_load(work, args.records, args.minutes, args.density)
            rows = sum(pl.read_parquet(f, columns=["frame"]).height for f in (data / "tracks_2hz").glob("*/*/*.parquet"))
        else:
            rows = write_load(data, args.records, args.minutes, args.agents)
        print(f"synthetic load: {args.records} records x {args.minutes} min, {rows:,} rows "
              f"({rows / (args.records * args.minutes * 120):.1f} agents/frame) in {time.perf_counter() - t:.1f} s")
        satp_bin = Path(sys.executable).with_name("satp")
        t = time.perf_counter()
        subprocess.run([str(satp_bin), "build-windows", str(data), "--force", "--allow-empty"], check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t
        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        peak, cpu = ru.ru_maxrss / 1024**2, ru.ru_utime + ru.ru_stime  # KiB -> GiB; s
        n = len(WindowStore(data / "windows"))
        inproc = json.loads((data / "windows" / "build_report.json").read_text())["seconds"]
        size = sum(p.stat().st_size for p in (data / "windows").iterdir()) / 1024**3
        print(f"satp build-windows: {n:,} samples in {wall:.2f} s wall (incl. process start; build_windows itself {inproc:.2f} s; "
              f"CPU {cpu:.2f} s) = {n / wall:,.0f} samples/s, peak RSS {peak:.2f} GiB, output {size:.2f} GiB  "
              f"[targets: <= 60 s, <= 4 GiB]; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")

        one = work / "one"
        src = sorted((data / "tracks_2hz").glob("dataset=*/record=*/part-0.parquet"))[0]
        dst = one / src.relative_to(data)
        dst.parent.mkdir(parents=True)
        shutil.copy(src, dst)
        t_e2e = best_of(3, lambda: build_windows(one, force=True, require_splits=()))  # one record: no val split
        t_core = best_of(3, lambda: core_windows(src))
        t_loop = best_of(2, lambda: loop_windows(src))
        t_grip = best_of(1, lambda: grip_windows(src))
        ref = loop_windows(src)
        st = WindowStore(one / "windows")
        err = max(float(np.abs(st.array(k)[:] - ref[k]).max()) for k in ("hist_xy", "fut_xy", "origin", "features"))
        print(f"one record ({len(st):,} samples): vectorised core (read + pivot + gather + index, best of 3) "
              f"{t_core:.2f} s, build_windows end to end (+ manifest hash, .npy/.parquet writes) {t_e2e:.2f} s")
        print(f"  GRIP data_process-style per-frame loop {t_grip:.2f} s -> {t_grip / t_core:.1f}x core, "
              f"{t_grip / t_e2e:.1f}x end to end  [target >= 20x]")
        print(f"  lean per-frame dict loop (best of 2) {t_loop:.2f} s -> {t_loop / t_core:.1f}x core, "
              f"{t_loop / t_e2e:.1f}x end to end; max |diff| vs lean loop {err:.1e}")
    finally:
        if args.out is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()

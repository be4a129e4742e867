"""Benchmark (not a test): a soak of the online path, one ``SelfAwarePredictor`` for >= 100,000 raw frames.

Streams the real INTERACTION recordings of ``DR_USA_Intersection_GL`` (60 files, 10 Hz, ~2,600 frames
each; ``../shared/data/interaction_full``) end to end through ONE predictor instance, looping over them
until ``--frames`` raw frames have been fed. Recording r of loop l is shifted in time so that it starts
``--gap`` seconds after the previous one ended (the clock only moves forward), and its track ids are
prefixed with ``l.r:`` (ids restart in every recording), so every recording's tracks leave for good when it ends.

All recordings are read first (the adapter of ``satp ingest``) into numpy structured arrays, so that the
resident set measured during the stream is the predictor's, not the reader's. Then, per raw frame,
``p.step(frame)`` is timed (``time.perf_counter``) and checked; nothing else is inside the timed region.

Reported: frames/s over the whole stream (every raw frame; the model runs on the 1 in 5 that close a
2 Hz grid time), p50 / p99 of ``.step`` over the predicting frames of the first and the last 10 % of the
stream (after the warm-up), the resident set size (``/proc/self/statm``) at the start, after the warm-up,
every 10 % and at the end, and the predictor's state size (raw samples kept, ring tracks).

Asserted (the benchmark exits 1 naming the failure):

- every frame is answered: ``step`` returns a result for that frame's time, finite predictions and
  estimates for every reported agent, and every frame that closes a grid time while some agent has a full
  history (tracked here, independently) reports agents;
- state bounded by the agents present: after every frame the raw samples kept are at most the tracks seen
  within ``max_gap`` (+ the frame's own), and the grid ring's tracks at most those seen within the last
  ``history`` grid frames; on the first frame of each recording (after the gap) both hold that frame's tracks only;
- RSS growth after the warm-up below 5 % (``--max-growth``).

Usage: python benchmarks/bench_soak.py --run OUT/run [--frames 100000] [--threads 1] [--method sa]
       [--recordings DIR] [--warmup 5000] [--gap 10] [--json FILE]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

_GL = "shared/data/interaction_full/recorded_trackfiles/DR_USA_Intersection_GL"
#: ``../shared`` beside the checkout (or beside a folder above it, for a git worktree)
GL = next((q / _GL for q in Path(__file__).resolve().parents[1].parents if (q / _GL).is_dir()),
          Path(__file__).resolve().parents[1].parent / _GL)
FIELDS = ("track_id", "agent_type", "x", "y", "vx", "vy", "heading", "length", "width")


def rss_mb() -> float:
    """Resident set size of this process (MiB)."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def load_recordings(folder: Path) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """(name, rows as a structured array sorted by (t, track_id), frame start offsets, frame times) per file."""
    from satp.online.replay import read_raw_record

    out = []
    for f in sorted(folder.glob("vehicle_tracks_*.csv")):
        _, rec, df = read_raw_record(f)
        df = df.sort(["t", "track_id"])
        t = df["t"].to_numpy()
        width = max(8, int(df["track_id"].str.len_chars().max()) + 12)
        rows = np.zeros(df.height, dtype=[("track_id", f"U{width}"), ("agent_type", "U12"), ("t", "f8"),
                                          *[(c, "f8") for c in FIELDS[2:]]])
        rows["track_id"] = df["track_id"].to_numpy().astype(str)
        rows["agent_type"] = df["agent_type"].to_numpy().astype(str)
        rows["t"] = t
        for c in FIELDS[2:]:
            rows[c] = df[c].fill_null(np.nan).to_numpy().astype(np.float64)
        starts = np.flatnonzero(np.r_[True, t[1:] != t[:-1]])
        out.append((rec, rows, starts, t[starts]))
    if not out:
        raise SystemExit(f"error: {folder}: no vehicle_tracks_*.csv")
    return out


def stats(ms: list[float]) -> str:
    a = np.asarray(ms)
    if not a.size:
        return "n=0"
    p50, p99 = np.percentile(a, [50, 99])
    return f"n={a.size:6d}  p50 {p50:6.2f} ms  p99 {p99:6.2f} ms  max {a.max():7.2f} ms"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, type=Path, help="RUN_DIR (or a pipeline --out) of a trained run")
    ap.add_argument("--recordings", type=Path, default=GL, help="folder of INTERACTION vehicle_tracks_NNN.csv")
    ap.add_argument("--frames", type=int, default=100_000, help="raw frames to stream (looping over the files)")
    ap.add_argument("--warmup", type=int, default=5_000, help="raw frames before the RSS baseline")
    ap.add_argument("--gap", type=float, default=10.0, help="seconds between one recording's end and the next")
    ap.add_argument("--method", default="sa")
    ap.add_argument("--variant", default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-growth", type=float, default=0.05, help="allowed RSS growth after the warm-up")
    ap.add_argument("--json", type=Path, default=None, help="write the summary here too")
    a = ap.parse_args()

    import torch

    from satp.online import SelfAwarePredictor

    torch.set_num_threads(a.threads)
    t_load = time.perf_counter()
    recs = load_recordings(a.recordings)
    t_load = time.perf_counter() - t_load
    p = SelfAwarePredictor.from_run(a.run, method=a.method, variant=a.variant, device="cpu", dataset=None)
    h = p.history
    hz, H, max_gap = p.hz, p.H, h.max_gap
    ring_window = H / hz + 1e-9  # a track unseen at H grid times has left the ring
    gc.collect()
    rss0 = rss_mb()
    load0 = os.getloadavg()
    print(f"{len(recs)} recordings of {a.recordings.name} read in {t_load:.1f} s "
          f"({sum(len(r[2]) for r in recs):,} frames, {sum(len(r[1]) for r in recs):,} rows); "
          f"method {p.method.method} {p.method.variant}; {a.threads} thread(s); hz {hz:g}, T_h {H}, V {p.V}")

    # preallocated, so that the benchmark's own bookkeeping does not grow the resident set it measures
    step_ms, predicting = np.zeros(a.frames), np.zeros(a.frames, dtype=bool)
    rss_trace: list[tuple[int, float]] = [(0, rss0)]
    rss_warm = None
    failures: list[str] = []
    last_seen: dict[str, float] = {}  # track -> last raw time (this benchmark's own bookkeeping)
    first_full: dict[str, float] = {}  # track -> first raw time
    offset, clock_end, n, loop = 0.0, -np.inf, 0, 0
    max_state = (0, 0)
    t_start = time.perf_counter()
    while n < a.frames:
        for r_i, (rec, rows, starts, times) in enumerate(recs):
            if n >= a.frames:
                break
            offset = (clock_end + a.gap - times[0]) if np.isfinite(clock_end) else 0.0
            prefix = f"{loop}.{r_i}:"
            ends = np.r_[starts[1:], len(rows)]
            for j in range(len(starts)):
                if n >= a.frames:
                    break
                fr = rows[starts[j]:ends[j]].copy()
                fr["t"] += offset
                fr["track_id"] = np.char.add(prefix, fr["track_id"])
                t = float(fr["t"][0])
                k_before = h.k
                t0 = time.perf_counter()
                res = p.step(fr)
                step_ms[n] = (time.perf_counter() - t0) * 1e3
                n += 1
                ids = fr["track_id"]
                for tid in ids.tolist():
                    last_seen[tid] = t
                    first_full.setdefault(tid, t)
                # ---- answered
                closed = h.k is not None and h.k != k_before
                predicting[n - 1] = bool(res.n)
                if res.t != t:
                    failures.append(f"frame {n}: result for t = {res.t}, fed t = {t}")
                if res.n and not (np.isfinite(res.pred).all() and (res.est is None or np.isfinite(res.est).all())):
                    failures.append(f"frame {n}: non-finite prediction or estimate")
                if closed and not res.n:
                    # someone present now and at every one of the H grid times before: it must be reported
                    span = (H - 1) / hz + 1.0 / hz  # first sample at or before the first history grid time
                    full = [tid for tid in ids.tolist() if t - first_full[tid] >= span + 1e-9]
                    if full:
                        failures.append(f"frame {n} (t = {t:.1f} s) closed a grid time with {len(full)} agents "
                                        "of full history but reported none")
                # ---- state bounded by the agents present
                if len(last_seen) > 4 * len(ids) + 64:  # prune the bookkeeping itself
                    cut = t - max(ring_window, max_gap) - 1.0
                    for tid in [k for k, v in last_seen.items() if v < cut]:
                        del last_seen[tid]
                        first_full.pop(tid, None)
                n_raw = len(h.last) if h.last is not None else 0
                n_ring = len(h.ids)
                max_state = (max(max_state[0], n_raw), max(max_state[1], n_ring))
                if j == 0 or n % 50 == 0:
                    live_raw = sum(1 for v in last_seen.values() if t - v <= max_gap + 1e-9)
                    live_ring = sum(1 for v in last_seen.values() if t - v <= ring_window + 1.0 / hz)
                    if n_raw > live_raw or n_ring > live_ring:
                        failures.append(f"frame {n}: state {n_raw} raw / {n_ring} ring tracks, live "
                                        f"{live_raw} / {live_ring}")
                    if j == 0 and (n_raw != len(ids) or not set(h.ids.tolist()) <= set(ids.tolist())):
                        failures.append(f"frame {n}: first frame of {rec} (loop {loop}) holds {n_raw} raw / "
                                        f"{n_ring} ring tracks, {len(ids)} present: left tracks not forgotten")
                if n == a.warmup:
                    gc.collect()
                    rss_warm = rss_mb()
                    rss_trace.append((n, rss_warm))
                elif n % max(1, a.frames // 10) == 0:
                    rss_trace.append((n, rss_mb()))
                if len(failures) > 20:
                    break
            clock_end = float(times[-1] + offset)
        loop += 1
        if len(failures) > 20:
            break
    wall = time.perf_counter() - t_start
    gc.collect()
    rss1 = rss_mb()
    rss_trace.append((n, rss1))
    load1 = os.getloadavg()

    step_ms_a, pred_a = step_ms[:n], predicting[:n]
    body = np.arange(len(step_ms_a)) >= min(a.warmup, len(step_ms_a) // 2)
    idx = np.flatnonzero(body)
    tenth = max(1, len(idx) // 10)
    first, last = idx[:tenth], idx[-tenth:]
    first_ms = step_ms_a[first][pred_a[first]].tolist()
    last_ms = step_ms_a[last][pred_a[last]].tolist()
    base = rss_warm if rss_warm is not None else rss0
    growth = (rss1 - base) / base
    summary = {
        "frames": n, "loops": loop, "recordings": len(recs), "wall_s": wall, "frames_per_s": n / wall,
        "predicting_frames": int(pred_a.sum()),
        "first_10pct": {"n": len(first_ms), "p50_ms": float(np.median(first_ms)) if first_ms else None,
                        "p99_ms": float(np.percentile(first_ms, 99)) if first_ms else None},
        "last_10pct": {"n": len(last_ms), "p50_ms": float(np.median(last_ms)) if last_ms else None,
                       "p99_ms": float(np.percentile(last_ms, 99)) if last_ms else None},
        "rss_mb": {"start": rss0, "after_warmup": rss_warm, "end": rss1, "trace": rss_trace},
        "rss_growth_after_warmup": growth, "max_state": {"raw": max_state[0], "ring": max_state[1]},
        "load_average": {"before": load0, "after": load1}, "cpus": os.cpu_count(), "threads": a.threads,
        "torch": torch.__version__, "method": p.method.method, "variant": p.method.variant,
        "failures": failures[:20],
    }
    print(f"{n:,} raw frames ({int(pred_a.sum()):,} predicting) in {loop} loop(s) over {len(recs)} recordings: "
          f"{wall:.1f} s, {n / wall:,.0f} frames/s")
    print(f"predicting frames, first 10 %: {stats(first_ms)}")
    print(f"predicting frames, last 10 %:  {stats(last_ms)}")
    print(f"RSS start {rss0:.1f} MiB, after warm-up ({a.warmup:,} frames) {base:.1f} MiB, end {rss1:.1f} MiB: "
          f"{100 * growth:+.2f} % after warm-up (allowed < {100 * a.max_growth:.0f} %)")
    print("RSS trace (frame: MiB): " + ", ".join(f"{k:,}: {v:.1f}" for k, v in rss_trace))
    print(f"largest state: {max_state[0]} raw samples, {max_state[1]} ring tracks")
    print(f"load average before {load0[0]:.2f}, after {load1[0]:.2f} (cores: {os.cpu_count()})")
    if a.json is not None:
        a.json.write_text(json.dumps(summary, indent=1))
    ok = True
    if growth >= a.max_growth:
        print(f"FAILED: RSS grew {100 * growth:.2f} % after the warm-up", file=sys.stderr)
        ok = False
    if failures:
        print("FAILED:\n  " + "\n  ".join(failures[:20]), file=sys.stderr)
        ok = False
    if n < a.frames:
        print(f"FAILED: streamed {n} of {a.frames} frames", file=sys.stderr)
        ok = False
    print("soak: all checks passed" if ok else "soak: FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

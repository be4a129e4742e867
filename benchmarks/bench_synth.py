"""Benchmark: time and peak memory of generating one SinD-size record.

Run: .venv/bin/python benchmarks/bench_synth.py [--minutes 15] [--density 4.5]
Prints wall time, rows written and the peak RSS growth (psutil sampling every 50 ms) against a 1-minute baseline from the same run.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import psutil

from satp.data.synth import synth_sind


def _run(out: Path, minutes: float, density: float) -> dict:
    proc = psutil.Process()
    base = proc.memory_info().rss
    peak = [base]
    stop = threading.Event()

    def sample():
        while not stop.is_set():
            peak[0] = max(peak[0], proc.memory_info().rss)
            time.sleep(0.05)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    t0 = time.perf_counter()
    folder = synth_sind(out, records=1, minutes=minutes, seed=0, density=density)[0]
    wall = time.perf_counter() - t0
    stop.set()
    th.join()
    with open(folder / "Veh_smoothed_tracks.csv") as f:
        rows = sum(1 for _ in f) - 1
    size = sum(p.stat().st_size for p in folder.iterdir())
    return {"minutes": minutes, "density": density, "wall_s": wall, "veh_rows": rows,
            "rss_peak_growth_mb": (peak[0] - base) / 2**20,
            "mb_written": size / 2**20}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=15.0)
    ap.add_argument("--density", type=float, default=4.5, help="x Tianjin rates; 4.5 gives ~600k vehicle rows in 15 min")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        b = _run(Path(d) / "base", 1.0, a.density)
        r = _run(Path(d) / "full", a.minutes, a.density)
        r1 = _run(Path(d) / "default", a.minutes, 1.0)
    for x in (b, r, r1):
        print(" ".join(f"{k}={v:.2f}" if isinstance(v, float) else f"{k}={v}" for k, v in x.items()))
    print(f"ratio full/baseline: time {r['wall_s'] / b['wall_s']:.1f}x for {r['veh_rows'] / max(b['veh_rows'], 1):.1f}x rows")


if __name__ == "__main__":
    main()

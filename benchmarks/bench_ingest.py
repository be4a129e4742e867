"""Benchmark (not a test): full SinD ingest vs a bare polars CSV->Parquet floor vs naive pandas.

Generates a SinD-format ``Veh_smoothed_tracks.csv`` (>= 600,000 rows, the real
columns, random but well-formed values), then times in the same run, each in
its own subprocess (wall time inside the child, peak RSS from
``resource.getrusage(RUSAGE_SELF).ru_maxrss``):

(a) ``satp.data.ingest.ingest_sind`` of the record folder (every check and repair),
(b) the floor: ``pl.scan_csv(f).sink_parquet(out)``,
(c) naive ``pandas.read_csv(f).to_parquet(out)``.

Prints times, MB/s, peak memory and the ratios a/b, a/c, peak_a/CSV size.
Usage: python benchmarks/bench_ingest.py [--rows 600000] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import polars as pl

CHILD = {
    "a_satp_ingest": "from satp.data.ingest import ingest_sind; ingest_sind(RAW, OUT + '/data', force=True)",
    "b_polars_floor": "import polars as pl; pl.scan_csv(CSV).sink_parquet(OUT + '/floor.parquet')",
    "c_pandas_naive": "import pandas as pd; pd.read_csv(CSV).to_parquet(OUT + '/pandas.parquet')",
}
WRAP = """
import resource, sys, time, json
RAW, CSV, OUT = sys.argv[1], sys.argv[2], sys.argv[3]
t0 = time.perf_counter()
{body}
dt = time.perf_counter() - t0
print(json.dumps({{"s": dt, "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}))
"""


def make_csv(path: Path, rows: int, seed: int = 0) -> None:
    """A well-formed SinD vehicle file: ~600 tracks of ~1000 frames, 100.1 ms steps."""
    rng = np.random.default_rng(seed)
    per = 1000
    n_tr = -(-rows // per)
    tid = np.repeat(np.arange(n_tr), per)[:rows]
    frame = (np.tile(np.arange(per), n_tr) + np.repeat(rng.integers(0, 30000, n_tr), per))[:rows]
    types = np.array(["car", "truck", "bus", "motorcycle", "bicycle", "tricycle"])
    f = lambda: rng.normal(0, 10, rows)  # noqa: E731
    df = pl.DataFrame({
        "track_id": tid, "frame_id": frame, "timestamp_ms": frame * (1000 / 29.97 * 3),
        "agent_type": types[np.repeat(rng.integers(0, 6, n_tr), per)[:rows]],
        "x": f(), "y": f(), "vx": f(), "vy": f(), "yaw_rad": rng.uniform(-3.14, 3.14, rows),
        "heading_rad": rng.uniform(-3.14, 3.14, rows), "length": rng.uniform(1, 12, rows), "width": rng.uniform(0.5, 3, rows),
        "ax": f(), "ay": f(), "v_lon": f(), "v_lat": f(), "a_lon": f(), "a_lat": f(),
    })
    path.parent.mkdir(parents=True, exist_ok=True)
    df.write_csv(path)


def run_child(name: str, raw: Path, csv: Path, out: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    code = WRAP.format(body=CHILD[name])
    p = subprocess.run([sys.executable, "-c", code, str(raw), str(csv), str(out)], capture_output=True, text=True)
    if p.returncode:
        raise SystemExit(f"{name} failed:\n{p.stderr}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=600_000)
    ap.add_argument("--keep", type=Path, default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as td:
        root = args.keep or Path(td)
        raw = root / "raw" / "Bench" / "rec_1"
        csv = raw / "Veh_smoothed_tracks.csv"
        make_csv(csv, args.rows)
        mb = csv.stat().st_size / 1e6
        print(f"CSV: {args.rows:,} rows, {mb:.1f} MB")
        res = {n: run_child(n, raw, csv, root / f"out_{n}") for n in CHILD}
        for n, r in res.items():
            print(f"{n:16s} {r['s']:7.3f} s {mb / r['s']:8.1f} MB/s  peak RSS {r['maxrss_mb']:7.1f} MB "
                  f"({r['maxrss_mb'] / mb:.2f}x CSV)")
        a, b, c = (res[n]["s"] for n in CHILD)
        print(f"ratio a/b (target <= 2): {a / b:.2f}   ratio a/c (target <= 1): {a / c:.2f}   "
              f"peak a / CSV (target <= 3): {res['a_satp_ingest']['maxrss_mb'] / mb:.2f}")


if __name__ == "__main__":
    main()

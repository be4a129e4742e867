"""Benchmark (not a test): satp's ingest of the real INTERACTION intersections vs a bare polars read.

Reads every ``vehicle_tracks_NNN.csv`` under ``../shared/data/interaction_full/recorded_trackfiles``
(DR_USA_Intersection_GL, 60 recordings, and DR_USA_Intersection_EP0, 8: 1,785,400 rows in 68 files)
and times, in the same run, each in its own subprocess (wall time inside the child, imports excluded;
CPU seconds of all its threads and peak RSS from ``resource.getrusage(RUSAGE_SELF)``), ``--repeats``
times interleaved (medians):

(a) ``satp.data.ingest.ingest_interaction`` of the folder (every check, repair, report, commit),
(b) the bare read: ``pl.read_csv(f)`` of every file (the same 68 CSVs, nothing written),
(c) the bare conversion: ``pl.scan_csv(f).sink_parquet(...)`` of every file,
(e) the floor: what no ingest can skip, without a single check: the SHA-256 of every file (the manifest's),
    the typed read (track ids as strings, as satp reads them) and satp's Parquet write of what was read
    (:func:`satp.io.write_parquet`, LZ4, dictionary strings, statistics: the settings of the ingest's partitions),
(d) once, after (a): ``resample`` (2 Hz) + ``build_windows`` (stride 1, 40 slots: the science run's
    windows, pipeline/interaction_gl.toml) of what (a) wrote, for their peak RSS (target: < 4 GB).

Prints first the headline, satp ingest / bare read in wall time and in CPU seconds (target <= 2x, both), then
rows/s of each, the ratios a/c and e/b, the CPU seconds, the peak RSS and the load average before and after.
The machine is shared: only the ratios of one run mean anything; satp's ingest works on two records
at once (threads), the bare read is one thread, so on a machine with idle cores the wall ratio is
below the CPU ratio and on a saturated one it moves towards it. Exits 0 with one line when the data
is absent.
Usage: python benchmarks/bench_ingest_real.py [--raw DIR] [--repeats 3] [--no-windows]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_RAW = REPO.parent / "shared" / "data" / "interaction_full" / "recorded_trackfiles"

#: name -> (imports, untimed; the timed body)
CHILD = {
    "a_satp_ingest": ("from satp.data.ingest import ingest_interaction",
                      "ingest_interaction(RAW, OUT + '/data', force=True)"),
    "b_polars_read": ("import polars as pl", "for f in FILES: pl.read_csv(f)"),
    "c_polars_parquet": ("import polars as pl",
                         "for i, f in enumerate(FILES): pl.scan_csv(f).sink_parquet(OUT + f'/{i}.parquet')"),
    "e_floor": ("import polars as pl\nfrom satp.io import file_hash, write_parquet\n"
                "from satp.data.ingest.stage import COMPRESSION\n"
                "from satp.data.ingest.tracks import BASE_DTYPES\nTYPES = {**BASE_DTYPES, 'psi_rad': pl.Float64}",
                "for i, f in enumerate(FILES):\n"
                "    file_hash(f)\n"
                "    df = pl.read_csv(f, glob=False, infer_schema=False, schema_overrides=TYPES)\n"
                "    write_parquet(df.to_arrow(), OUT + f'/{i}.parquet', compression=COMPRESSION,\n"
                "                  use_dictionary=[c for c, t in df.schema.items() if t == pl.String])"),
    "d_resample_windows": ("from satp.data.resample import resample\nfrom satp.data.windows import build_windows",
                           "resample(OUT + '/data', hz=2.0, max_gap=0.5, force=True)\n"
                           "build_windows(OUT + '/data', stride=1, max_agents=40, force=True,\n"
                           "              splits={'test_only': [], 'fractions': {'train': 0.6, 'val': 0.1, 'test': 0.3}})"),
}
WRAP = """
import json, resource, sys, time
RAW, OUT = sys.argv[1], sys.argv[2]
FILES = json.loads(sys.argv[3])
{setup}
r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
{body}
dt, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF)
cpu = r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime
print(json.dumps({{"s": dt, "cpu_s": cpu, "maxrss_mb": r1.ru_maxrss / 1024}}))
"""


def run_child(name: str, raw: Path, out: Path, files: list[str]) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    setup, body = CHILD[name]
    code = WRAP.format(setup=setup, body=body)
    p = subprocess.run([sys.executable, "-c", code, str(raw), str(out), json.dumps(files)], capture_output=True,
                       text=True, cwd=REPO)
    if p.returncode:
        raise SystemExit(f"{name} failed:\n{p.stderr}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--raw", type=Path, default=DEFAULT_RAW)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-windows", action="store_true", help="skip (d)")
    args = ap.parse_args()
    if not args.raw.is_dir():
        print(f"skipped: {args.raw} not present (the real INTERACTION intersections, ../shared/data)")
        return
    files = sorted(str(p) for p in args.raw.glob("*/vehicle_tracks_*.csv"))
    import polars as pl

    rows = sum(pl.scan_csv(f).select(pl.len()).collect().item() for f in files)
    mb = sum(Path(f).stat().st_size for f in files) / 1e6
    load0 = os.getloadavg()
    res: dict[str, list[dict]] = {k: [] for k in ("a_satp_ingest", "b_polars_read", "c_polars_parquet", "e_floor")}
    with tempfile.TemporaryDirectory() as td:
        for i in range(args.repeats):
            for name in res:  # interleaved: a load change hits every method alike
                res[name].append(run_child(name, args.raw, Path(td) / f"{name}_{i}", files))
        med = {k: statistics.median(r["s"] for r in v) for k, v in res.items()}
        cpu = {k: statistics.median(r["cpu_s"] for r in v) for k, v in res.items()}
        rss = {k: max(r["maxrss_mb"] for r in v) for k, v in res.items()}
        load1 = os.getloadavg()
        wall = med["a_satp_ingest"] / med["b_polars_read"]
        cpur = cpu["a_satp_ingest"] / cpu["b_polars_read"]
        print(f"satp ingest / bare polars read: {wall:.2f}x wall, {cpur:.2f}x CPU (target <= 2x both; "
              f"{med['a_satp_ingest']:.2f} s / {cpu['a_satp_ingest']:.2f} CPU s against "
              f"{med['b_polars_read']:.2f} s / {cpu['b_polars_read']:.2f} CPU s)")
        print(f"{len(files)} files, {rows:,} rows, {mb:.0f} MB CSV; medians of {args.repeats} interleaved repeats; "
              f"load average {load0[0]:.2f} before, {load1[0]:.2f} after")
        for k in res:
            print(f"  {k:18s} {med[k]:7.2f} s  {rows / med[k]:12,.0f} rows/s  CPU {cpu[k]:6.2f} s  "
                  f"peak RSS {rss[k]:7.0f} MB")
        print(f"  ratio satp ingest / polars CSV->Parquet:  {med['a_satp_ingest'] / med['c_polars_parquet']:.2f}x wall, "
              f"{cpu['a_satp_ingest'] / cpu['c_polars_parquet']:.2f}x CPU")
        print(f"  floor (hash + read + write, no checks) / bare read: {med['e_floor'] / med['b_polars_read']:.2f}x wall, "
              f"{cpu['e_floor'] / cpu['b_polars_read']:.2f}x CPU; satp ingest / floor: "
              f"{med['a_satp_ingest'] / med['e_floor']:.2f}x wall, {cpu['a_satp_ingest'] / cpu['e_floor']:.2f}x CPU")
        if not args.no_windows:
            d = run_child("d_resample_windows", args.raw, Path(td) / "a_satp_ingest_0", files)
            print(f"  d_resample_windows {d['s']:7.2f} s  peak RSS {d['maxrss_mb']:7.0f} MB (target < 4096 MB)")


if __name__ == "__main__":
    main()

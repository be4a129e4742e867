"""Compare the Parquet tables of two pipeline out folders (used to check a refactor changes no result).

Usage: python tools/compare_runs.py OUT_A OUT_B [--ignore efficiency.parquet]

Every table is compared as data (schema and rows, via polars ``equals``); the
files' bytes may differ only in the provenance a table carries in its Parquet
metadata (code version, input hashes). Exit 1 when a table differs or exists in
one folder only. ``efficiency.parquet`` holds wall-clock timings and is ignored
by default.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import polars as pl


def tables(root: Path) -> set[Path]:
    return {p.relative_to(root) for p in root.rglob("*.parquet") if not any(s.startswith(".") for s in p.parts)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--ignore", nargs="*", default=["efficiency.parquet"])
    args = ap.parse_args()
    ta, tb = tables(args.a), tables(args.b)
    only = sorted(str(p) for p in ta ^ tb)
    common = sorted(p for p in ta & tb if p.name not in args.ignore)
    differ = [str(p) for p in common if not pl.read_parquet(args.a / p).equals(pl.read_parquet(args.b / p))]
    print(f"{len(common)} tables compared; differ: {differ or 'none'}; in one folder only: {only or 'none'}")
    return 1 if differ or only else 0


if __name__ == "__main__":
    sys.exit(main())

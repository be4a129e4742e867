"""Reading the hive-partitioned Parquet tables that stages write.

Partition folders are ``<key>=<value>``. A value is written with the
characters a partition path cannot hold percent-encoded (Hive's convention:
``%`` itself, ``/``, ``=``, the glob characters ``* ? [ ] { }``, ``\\`` and
control characters, e.g. ``a=b`` -> ``record=a%3Db``, ``50%`` -> ``record=50%25``)
and everything else as it is (spaces, quotes, unicode: ``Xi'an``, ``西安_412``).
Hive readers decode it back: polars' and DuckDB's ``hive_partitioning``
percent-decode partition values, and :func:`partition_values` does the same
for code that reads folder names, so every name round-trips exactly.
"""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote

import polars as pl

#: Characters percent-encoded in a partition value (see the module docstring).
_UNSAFE = re.compile(r"[%/=*?\[\]{}\\\x00-\x1f\x7f]")
#: Hive's folder value for null: readers return null for it however it is encoded, so no value may be it.
HIVE_NULL = "__HIVE_DEFAULT_PARTITION__"


def encode_value(value: str) -> str:
    """``value`` as a partition folder value (the inverse of :func:`decode_value`).

    Raises ValueError for an empty value and for Hive's null marker
    :data:`HIVE_NULL`, which no reader would give back.
    """
    value = str(value)
    if value in ("", HIVE_NULL):
        raise ValueError(f"partition value {value!r} cannot be stored: hive readers read it back as null")
    return _UNSAFE.sub(lambda m: f"%{ord(m.group()):02X}", value)


def decode_value(text: str) -> str:
    """The partition value a folder value ``text`` stands for (percent-decoding, as hive readers do)."""
    return unquote(text)


def partition_values(path: str | Path, folder: str | Path) -> dict[str, str]:
    """Decoded ``{key: value}`` of the ``key=value`` folders between ``folder`` and ``path``."""
    parts = Path(path).relative_to(folder).parts
    return {k: decode_value(v) for k, _, v in (seg.partition("=") for seg in parts if "=" in seg)}


def scan(folder: str | Path) -> pl.LazyFrame:
    """Lazily scan ``folder/**/*.parquet`` with hive partition columns as (decoded) strings."""
    folder = Path(folder)
    files = sorted(folder.glob("**/*.parquet"))
    if not files:
        raise FileNotFoundError(f"{folder}: no parquet files")
    parts = [seg.split("=", 1)[0] for seg in files[0].relative_to(folder).parts[:-1] if "=" in seg]
    return pl.scan_parquet(
        folder / "**/*.parquet",
        hive_partitioning=True,
        hive_schema={p: pl.String for p in parts},
        try_parse_hive_dates=False,
    )


def partition_path(folder: str | Path, **parts: str) -> Path:
    """``folder/k1=v1/k2=v2/part-0.parquet`` for the given partition values (in order, encoded)."""
    p = Path(folder)
    for k, v in parts.items():
        p = p / f"{k}={encode_value(v)}"
    return p / "part-0.parquet"

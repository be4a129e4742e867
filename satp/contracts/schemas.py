"""Table schemas as code, loaded from the versioned JSON files in ``schemas/``.

Each artifact table (tracks, windows_index, predictions, diagnostics, metrics,
efficiency, ...) has one JSON schema file naming its columns, dtypes, units,
nullability and enums. :func:`load` reads it; :meth:`Schema.validate` checks a
polars frame lazily and names the failing rows and column (after omega-prime's
``schemas.py``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import polars as pl
import pyarrow as pa

SCHEMA_DIR = Path(os.environ.get("SATP_SCHEMAS", Path(__file__).resolve().parent.parent / "_resources" / "schemas"))

_PL = {
    "string": pl.String,
    "int8": pl.Int8,
    "int16": pl.Int16,
    "int32": pl.Int32,
    "int64": pl.Int64,
    "float32": pl.Float32,
    "float64": pl.Float64,
    "bool": pl.Boolean,
}


class SchemaError(ValueError):
    """A table does not match its schema; the message names file, rows and column."""


@dataclass(frozen=True)
class Column:
    name: str
    dtype: str
    nullable: bool
    description: str
    unit: str | None = None
    enum: tuple[str, ...] | None = None


@dataclass(frozen=True)
class Schema:
    name: str
    version: int
    columns: tuple[Column, ...]
    partition_by: tuple[str, ...] = ()

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.columns]

    def column(self, name: str) -> Column:
        for c in self.columns:
            if c.name == name:
                return c
        raise KeyError(name)

    def polars_schema(self, exclude_partitions: bool = False) -> dict[str, pl.DataType]:
        return {
            c.name: _PL[c.dtype]
            for c in self.columns
            if not (exclude_partitions and c.name in self.partition_by)
        }

    def arrow_schema(self, exclude_partitions: bool = False) -> pa.Schema:
        return pa.schema(
            [
                pa.field(c.name, pl.DataFrame(schema={c.name: _PL[c.dtype]}).to_arrow().schema[0].type, nullable=c.nullable)
                for c in self.columns
                if not (exclude_partitions and c.name in self.partition_by)
            ],
            metadata={b"satp_schema": f"{self.name}/v{self.version}".encode()},
        )

    def conform(self, df: pl.DataFrame | pl.LazyFrame, exclude_partitions: bool = False):
        """Select the schema's columns in order, cast to the schema dtypes."""
        cols = self.polars_schema(exclude_partitions)
        return df.select([pl.col(n).cast(t) for n, t in cols.items()])

    def validate(
        self, df: pl.DataFrame | pl.LazyFrame, source: str = "<table>", exclude_partitions: bool = False,
        max_rows: int = 5,
    ) -> None:
        """Raise :class:`SchemaError` naming the file, failing rows and column.

        Checks: every column present; non-nullable columns have no nulls (and no
        NaN for floats); enum columns hold only enum members. Row numbers are
        0-based positions in ``df``.
        """
        lf = df.lazy() if isinstance(df, pl.DataFrame) else df
        present = set(lf.collect_schema().names())
        cols = [c for c in self.columns if not (exclude_partitions and c.name in self.partition_by)]
        missing = [c.name for c in cols if c.name not in present]
        if missing:
            raise SchemaError(f"{source}: missing required column(s) {missing} for schema {self.name}")
        checks = []
        for c in cols:
            bad = pl.lit(False)
            if not c.nullable:
                bad = bad | pl.col(c.name).is_null()
                if c.dtype.startswith("float"):
                    bad = bad | pl.col(c.name).is_nan()
            if c.enum is not None:
                bad = bad | (~pl.col(c.name).is_in(list(c.enum)) & pl.col(c.name).is_not_null())
            checks.append(bad.alias(c.name))
        flags = lf.with_row_index("__row").select([pl.col("__row"), *checks])
        failing = flags.filter(pl.any_horizontal([pl.col(c.name) for c in cols])).head(1000).collect()
        if failing.height:
            for c in cols:
                rows = failing.filter(pl.col(c.name))["__row"].head(max_rows).to_list()
                if rows:
                    what = "enum value outside " + str(list(c.enum)) if c.enum else "null/NaN in a non-nullable column"
                    raise SchemaError(f"{source}: rows {rows}: column '{c.name}': {what}")


@lru_cache(maxsize=None)
def load(name: str) -> Schema:
    """Load ``schemas/<name>.json``."""
    path = SCHEMA_DIR / f"{name}.json"
    if not path.exists():
        raise FileNotFoundError(f"no schema '{name}' in {SCHEMA_DIR}")
    raw = json.loads(path.read_text())
    cols = tuple(
        Column(
            name=c["name"],
            dtype=c["dtype"],
            nullable=bool(c.get("nullable", False)),
            description=c.get("description", ""),
            unit=c.get("unit"),
            enum=tuple(c["enum"]) if c.get("enum") else None,
        )
        for c in raw["columns"]
    )
    for c in cols:
        if c.dtype not in _PL:
            raise ValueError(f"{path}: column {c.name}: unknown dtype {c.dtype}")
    return Schema(raw["name"], int(raw["version"]), cols, tuple(raw.get("partition_by", ())))


def available() -> list[str]:
    return sorted(p.stem for p in SCHEMA_DIR.glob("*.json"))

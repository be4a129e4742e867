"""Test sets: the named groups of test rows that evaluate, calibrate and the report show one by one.

A *test set* is a named group of test windows. ``[evaluate] test_sets`` defines them:

* ``"dataset"`` (the default): one test set per dataset, named by it (``sind``, ``interaction``);
* ``"location"``: one per location (the windows' ``location``: an INTERACTION scenario such as
  ``DR_USA_Intersection_GL``, a SinD city), named by it;
* a table ``NAME = {dataset = ..., location = ..., record = ...}``: one set per entry, in the order
  written; each key a string or a list of strings, every key given must match (an empty table takes
  every test row). A row may belong to several sets; a test row that belongs to none is an error
  (nothing is dropped uncounted), and a set must lie within one dataset (calibration decides
  "in distribution" or "shift" per dataset).

``satp evaluate`` writes the assignment of every test window to ``RUN_DIR/test_sets.parquet``
(schema ``test_sets``: sample_id, dataset, test_set, set_order); ``satp calibrate`` and the report read
it (a run without it: one set per dataset), so the three always agree. The ``location`` of a window is
read from ``DATA_DIR/windows/samples.parquet`` (run.json's data_dir) when a definition needs it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, Union

import polars as pl

from satp.contracts.layout import DataLayout, RunLayout
from satp.contracts.schemas import load as load_schema

#: The spec a run without ``[evaluate] test_sets`` uses.
DEFAULT = "dataset"
#: The string specs: one set per value of that column.
BY_COLUMN = ("dataset", "location")
#: The keys of a named set's table.
FILTER_KEYS = ("dataset", "location", "record")

#: The annotation of ``test_sets`` (evaluate's keyword, [evaluate] test_sets).
Spec = Union[Literal["dataset", "location"], dict[str, dict[str, Union[str, list[str]]]]]


def check_spec(spec: Any) -> Spec:
    """``spec`` when it is a valid test-set definition; ValueError naming what is wrong otherwise."""
    if isinstance(spec, str):
        if spec not in BY_COLUMN:
            raise ValueError(f"test_sets = {spec!r}: expected one of {list(BY_COLUMN)} or a table "
                             "NAME = {location = ...}")
        return spec
    if not isinstance(spec, dict) or not spec:
        raise ValueError(f"test_sets = {spec!r}: expected one of {list(BY_COLUMN)} or a non-empty table "
                         "NAME = {location = ...}")
    for name, flt in spec.items():
        if not isinstance(flt, dict):
            raise ValueError(f"test_sets.{name} = {flt!r}: expected a table such as {{location = \"...\"}}")
        bad = sorted(set(flt) - set(FILTER_KEYS))
        if bad:
            raise ValueError(f"test_sets.{name}: unknown key(s) {bad}; allowed: {list(FILTER_KEYS)}")
        for k, v in flt.items():
            vals = [v] if isinstance(v, str) else v
            if not isinstance(vals, list) or not vals or not all(isinstance(x, str) for x in vals):
                raise ValueError(f"test_sets.{name}.{k} = {v!r}: expected a string or a non-empty list of strings")
    return spec


def needs_location(spec: Spec) -> bool:
    """Whether the definition reads the windows' locations (DATA_DIR/windows/samples.parquet)."""
    return spec == "location" or (isinstance(spec, dict) and any("location" in f for f in spec.values()))


def locations(data_dir: Path | None) -> pl.DataFrame:
    """sample_id -> location of every window (``DATA_DIR/windows/samples.parquet``)."""
    p = DataLayout(data_dir).windows / "samples.parquet" if data_dir is not None else None
    if p is None or not p.exists():
        raise ValueError(f"test_sets by location needs the windows' samples table ({p or 'DATA_DIR/windows/samples.parquet'}"
                         "; DATA_DIR is run.json's data_dir): not found")
    return pl.read_parquet(p, columns=["sample_id", "location"])


def assign(windows: pl.DataFrame, spec: Spec, data_dir: Path | None = None) -> pl.DataFrame:
    """The test-set rows of ``windows`` (columns sample_id, dataset, and record for a ``record`` filter).

    Returns one row per (window, set it belongs to): sample_id, dataset, test_set, set_order (the set's
    position in a table's definition; 0 for every set of ``"dataset"`` / ``"location"``, which the report
    orders by name), sorted by set_order, test_set, sample_id.
    Raises ValueError when a window belongs to no set, or a set spans several datasets.
    """
    spec = check_spec(spec)
    w = windows.unique("sample_id", keep="first").sort("sample_id")
    if needs_location(spec):
        loc = locations(data_dir)
        w = w.join(loc, on="sample_id", how="left")
        lost = w.filter(pl.col("location").is_null())
        if lost.height:
            raise ValueError(f"test_sets: {lost.height} test window(s) are not in {data_dir}/windows/samples.parquet "
                             f"(first sample_id {lost['sample_id'][0]}): the windows were rebuilt since the run")
    if isinstance(spec, str):
        out = w.select("sample_id", "dataset", pl.col(spec).alias("test_set"), pl.lit(0, dtype=pl.Int32).alias("set_order"))
    else:
        parts = []
        for i, (name, flt) in enumerate(spec.items()):  # per named set (a handful)
            cond = pl.lit(True)
            for k, v in flt.items():
                cond = cond & pl.col(k).is_in([v] if isinstance(v, str) else list(v))
            parts.append(w.filter(cond).select("sample_id", "dataset", pl.lit(name).alias("test_set"),
                                              pl.lit(i, dtype=pl.Int32).alias("set_order")))
        out = pl.concat(parts)
        none = w.join(out, on="sample_id", how="anti")
        if none.height:
            r = none.row(0, named=True)
            where = ", ".join(f"{k} {r[k]}" for k in ("dataset", "location", "record") if k in r)
            raise ValueError(f"test_sets: {none.height} test window(s) belong to no test set (first: sample_id "
                             f"{r['sample_id']}, {where}); add a set for them (e.g. {{dataset = \"{r['dataset']}\"}})")
        empty = [n for n in spec if n not in set(out["test_set"].to_list())]
        if empty:
            raise ValueError(f"test_sets: {empty} match no test window")
    multi = out.group_by("test_set").agg(pl.col("dataset").unique().sort()).filter(pl.col("dataset").list.len() > 1)
    if multi.height:
        r = multi.row(0, named=True)
        raise ValueError(f"test_sets: set {r['test_set']!r} spans datasets {r['dataset']}; a test set lies within one "
                         "dataset (calibration is in distribution or shift per dataset)")
    out = out.sort("set_order", "test_set", "sample_id")
    return load_schema("test_sets").conform(out)


def read(run_dir: str | Path) -> pl.DataFrame | None:
    """``RUN_DIR/test_sets.parquet`` (None when evaluate has not written it: one set per dataset)."""
    p = RunLayout(run_dir).test_sets
    return pl.read_parquet(p) if p.exists() else None


def attach(rows: pl.DataFrame, sets: pl.DataFrame | None) -> pl.DataFrame:
    """``rows`` (columns sample_id, dataset) with column ``test_set``: one copy per set a row's window is in.

    ``sets``: :func:`read`'s frame; None gives ``test_set = dataset``. Rows of windows in no set (other
    splits) keep ``test_set = dataset``."""
    if sets is None:
        return rows.with_columns(pl.col("dataset").alias("test_set"))
    j = rows.join(sets.select("sample_id", "test_set"), on="sample_id", how="left")
    return j.with_columns(pl.coalesce("test_set", "dataset").alias("test_set"))


def order(sets: pl.DataFrame | None) -> dict[str, int]:
    """test set -> its position (``set_order``), for sorting columns; empty without a table."""
    if sets is None:
        return {}
    return dict(sets.select("test_set", "set_order").unique().iter_rows())


__all__ = ["DEFAULT", "BY_COLUMN", "FILTER_KEYS", "Spec", "check_spec", "needs_location", "locations", "assign",
           "read", "attach", "order"]

"""DuckDB views over everything a run has written, for ad-hoc SQL.

``PATH`` may be

* a data directory (``DATA_DIR``: ``tracks/``, ``tracks_2hz/``, ``windows/``),
* a run directory (``RUN_DIR``: ``run.json``, ``predictions/``,
  ``diagnostics/``, ``metrics.parquet``, ``efficiency.parquet``); it also sees
  the views of the data directory named by ``run.json``'s ``data_dir``
  (absolute, or relative to the run directory),
* the pipeline's out directory (``DIR`` with ``DIR/data`` and ``DIR/run``),
  which sees both.

A reader never sees half a commit (an ingest's, calibrate's, evaluate's, ...):
a commit a killed writer left half done is finished first, under the folder's
lock, and a query that a commit overlapped is run again
(:func:`satp.commit.settle`, :func:`~satp.commit.consistent_read`); where
neither can be done (no write access) it is refused in one line saying what to run.

Views (only those whose files exist): ``tracks``, ``tracks_2hz`` (hive
partitions ``dataset`` / ``record`` as strings, exactly the names ingested:
the folder values are percent-encoded where a path cannot hold a character,
see :mod:`satp.contracts.tables`, and DuckDB's hive reader percent-decodes them, so no
second decoding is applied here), ``windows`` (=
``windows/index.parquet``), ``samples`` (``windows/samples.parquet``),
``predictions``, ``diagnostics`` (all ``<method>__<variant>.parquet`` files,
columns unioned by name), ``test_sets`` (the test set(s) of every test window), ``metrics``,
``efficiency``, and the tables of ``satp calibrate``: ``bounds``, ``coverage``, ``alarms``,
``slices``. ``metrics`` and the calibrate tables have a column ``test_set`` beside ``dataset``
(a run written before test sets: ``test_set = dataset``). Units are those of the
schemas in ``schemas/*.json`` (metres, seconds, ms). A run holding further predictors
(``RUN_DIR/predictors/<NAME>/``, ``satp import-predictions``) also has ``predictor_summary``
(per predictor and split: ADE, FDE, SAS; :func:`satp.eval.predictors.predictor_summary`) and
``predictor_metrics`` (every predictor's metrics rows, column ``predictor``).

Example::

    from satp.query import query
    print(query("runs/demo", "SELECT method, count(*) FROM predictions GROUP BY 1"))
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

from satp.contracts.layout import DataLayout, RunLayout
from satp.contracts.paths import run_data_dir

if TYPE_CHECKING:  # duckdb and pyarrow are imported when a query runs: `satp query --help` needs neither
    import duckdb

__all__ = ["resolve", "connect", "views", "query", "schema", "VIEWS", "PREDICTOR_VIEWS"]

#: Every view name, in the order ``--schema`` lists them (``satp query --help`` lists them with :data:`VIEW_HELP`).
VIEWS = ("tracks", "tracks_2hz", "windows", "samples", "predictions", "diagnostics", "test_sets", "metrics",
         "efficiency", "bounds", "coverage", "alarms", "slices")
#: The views of a run that holds further predictors (``RUN_DIR/predictors/``), listed after :data:`VIEWS`.
PREDICTOR_VIEWS = ("predictor_summary", "predictor_metrics")

#: What each view holds (``satp query --help``).
VIEW_HELP = {
    "tracks": "ingested tracks (DATA_DIR/tracks, hive columns dataset, record)",
    "tracks_2hz": "tracks on the 2 Hz grid",
    "windows": "one row per (sample, agent slot) of the windows (windows/index.parquet)",
    "samples": "one row per window sample, with its split",
    "predictions": "every method's predicted and true positions per agent and step (m)",
    "diagnostics": "every method's error estimates per agent and step",
    "test_sets": "the test set(s) of every test window (satp evaluate; [evaluate] test_sets)",
    "metrics": "AUCOC / SAS of Tables I-VI (column paper_table) per dataset and test set",
    "efficiency": "parameters and time per frame (satp bench-inference)",
    "bounds": "conformal bound radius (m) per agent, step, alpha and mode (satp calibrate)",
    "coverage": "achieved coverage and radius per method, alpha, mode and agent group (satp calibrate)",
    "alarms": "failure alarms per method: AUROC, threshold, recall at a budget (satp calibrate)",
    "slices": "ADE / FDE, SAS and coverage per scenario slice (satp calibrate)",
}


def _is_run_dir(p: Path) -> bool:
    return any((p / n).exists() for n in ("run.json", "predictions", "diagnostics", "metrics.parquet", "efficiency.parquet"))


def _is_data_dir(p: Path) -> bool:
    return any((p / n).exists() for n in ("tracks", "tracks_2hz", "windows"))


def resolve(path: str | Path) -> tuple[Path | None, Path | None]:
    """Return ``(data_dir, run_dir)`` for a data, run or pipeline out directory.

    Raises FileNotFoundError naming the path when it is none of these, or when
    ``run.json`` names a data directory that does not exist.
    """
    p = Path(path)
    if p.is_file():
        raise FileNotFoundError(
            f"{p}: is a file, not a folder; give the folder that holds it: a data directory (tracks/, tracks_2hz/, "
            "windows/), a run directory (run.json, predictions/) or a pipeline out directory (data/, run/), "
            f"e.g. {_suggest(p)}")
    if not p.is_dir():
        raise FileNotFoundError(f"{p}: no such directory")
    if (p / "run").is_dir() or (p / "data").is_dir():
        data = p / "data" if (p / "data").is_dir() else None
        run = p / "run" if (p / "run").is_dir() else None
        if data is None and run is not None:
            data = _data_of_run(run)
        return data, run
    if _is_run_dir(p):
        return _data_of_run(p), p
    if _is_data_dir(p):
        return p, None
    raise FileNotFoundError(
        f"{p}: not a data directory (tracks/, tracks_2hz/, windows/), a run directory "
        "(run.json, predictions/, metrics.parquet) or a pipeline out directory (data/, run/)"
    )


def _suggest(f: Path) -> Path:
    """The nearest of the 4 folders above file ``f`` (a partition file lies 4 below its data folder) that
    :func:`resolve` accepts, else ``f``'s folder."""
    for q in list(f.resolve().parents)[:4]:
        if q == Path(q.anchor):
            break
        if (q / "run").is_dir() or (q / "data").is_dir() or _is_run_dir(q) or _is_data_dir(q):
            return q
    return f.parent


def _data_of_run(run: Path) -> Path | None:
    return run_data_dir(run, required=False)


def _sql_str(p: Path) -> str:
    return "'" + str(p).replace("'", "''") + "'"


def _view_sources(data: Path | None, run: Path | None) -> dict[str, str]:
    """View name -> DuckDB table expression, for the files that exist."""
    src: dict[str, str] = {}
    if data is not None:
        for name in ("tracks", "tracks_2hz"):
            if any((data / name).glob("**/*.parquet")):
                glob = _sql_str(data / name / "**" / "*.parquet")
                src[name] = f"read_parquet({glob}, hive_partitioning=1, hive_types_autocast=0)"
        for name, file in (("windows", "index.parquet"), ("samples", "samples.parquet")):
            if (DataLayout(data).windows / file).exists():
                src[name] = f"read_parquet({_sql_str(data / 'windows' / file)})"
    if run is not None:
        for name in ("predictions", "diagnostics"):
            if any((run / name).glob("*.parquet")):
                src[name] = f"read_parquet({_sql_str(run / name / '*.parquet')}, union_by_name=1)"
        for name in ("test_sets", "metrics", "efficiency", "bounds", "coverage", "alarms", "slices"):  # calibrate: last 4
            if (run / f"{name}.parquet").exists():
                src[name] = f"read_parquet({_sql_str(run / f'{name}.parquet')})"
        import pyarrow.parquet as pq

        if "metrics" in src and "table" in pq.read_schema(RunLayout(run).metrics).names:  # before paper_table
            src["metrics"] = f'(SELECT * EXCLUDE ("table"), "table" AS paper_table FROM {src["metrics"]})'
        for name in ("metrics", "bounds", "coverage", "alarms", "slices"):  # written before test sets
            if name in src and "test_set" not in pq.read_schema(run / f"{name}.parquet").names:
                src[name] = f"(SELECT *, dataset AS test_set FROM {src[name]})"
    return src


def connect(path: str | Path) -> duckdb.DuckDBPyConnection:
    """An in-memory DuckDB connection with a view per existing table of ``path``.

    See the module docstring for what ``path`` may be and which views exist.
    """
    import duckdb

    data, run = resolve(path)
    from satp.commit import settle

    for folder in (data, run):  # a commit a killed writer left half done is finished first (or refused: one line)
        if folder is not None:
            settle(folder)
    con = duckdb.connect(":memory:")
    for name, expr in _view_sources(data, run).items():
        con.execute(f"CREATE VIEW {name} AS SELECT * FROM {expr}")
    if run is not None and (RunLayout(run).predictors_root).is_dir():
        _predictor_views(con, run)
    return con


def _predictor_views(con: duckdb.DuckDBPyConnection, run: Path) -> None:
    """``predictor_summary`` and ``predictor_metrics`` of a run that holds further predictors."""
    from satp.eval.predictors import predictor_summary

    con.register("__predictor_summary", predictor_summary(run).to_arrow())
    con.execute("CREATE VIEW predictor_summary AS SELECT * FROM __predictor_summary")
    parts = [("predictor", RunLayout(run).metrics)] + [(n, RunLayout(RunLayout(run).imported(n)).metrics)
                                                        for n in RunLayout(run).imported_names()]
    sel = [f"SELECT '{n}' AS predictor, * FROM read_parquet({_sql_str(p)})" for n, p in parts if p.exists()]
    if sel:
        con.execute("CREATE VIEW predictor_metrics AS " + " UNION ALL BY NAME ".join(sel))


def views(con: duckdb.DuckDBPyConnection) -> list[str]:
    """Names of the satp views defined on ``con``, in :data:`VIEWS` order."""
    have = {r[0] for r in con.execute("SELECT view_name FROM duckdb_views() WHERE NOT internal").fetchall()}
    return [v for v in VIEWS + PREDICTOR_VIEWS if v in have]


def _format(cols: list[str], rows: list[tuple], fmt: str) -> str:
    if fmt == "json":
        return json.dumps([dict(zip(cols, r)) for r in rows], indent=2, default=str)
    if fmt == "csv":
        import csv
        import io

        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(cols)
        w.writerows(rows)
        return buf.getvalue().rstrip("\n")
    if fmt == "table":
        cells = [cols] + [[_cell(v) for v in r] for r in rows]
        width = [max(len(row[i]) for row in cells) for i in range(len(cols))]
        line = lambda row: " | ".join(c.ljust(w) for c, w in zip(row, width))  # noqa: E731
        sep = "-+-".join("-" * w for w in width)
        return "\n".join([line(cells[0]), sep] + [line(r) for r in cells[1:]] + [f"({len(rows)} rows)"])
    raise ValueError(f"unknown format '{fmt}': use table, csv or json")


def _cell(v) -> str:
    if v is None:
        return "NULL"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def query(path: str | Path, sql: str, fmt: str = "table") -> str:
    """Run ``sql`` against the views of ``path``; return the result as text.

    ``fmt``: ``table`` (aligned columns, floats to 6 significant digits),
    ``csv`` (full precision) or ``json`` (a list of row objects).
    """
    import duckdb

    if fmt not in ("table", "csv", "json"):
        raise ValueError(f"unknown format '{fmt}': use table, csv or json")
    def read() -> tuple[list[str], list[tuple]]:
        con = connect(path)
        try:
            cur = con.execute(sql)
            cols = [d[0] for d in cur.description] if cur.description else []
            return cols, (cur.fetchall() if cols else [])
        except duckdb.Error as e:
            have = ", ".join(views(con)) or "none"
            raise ValueError(f"query failed on {path} (views: {have}): {e}") from e
        finally:
            con.close()

    # all old or all new: re-read when a commit (ingest, calibrate, evaluate, ...) ran while the query read
    from satp.commit import consistent_read

    cols, rows = consistent_read(resolve(path), read)
    return _format(cols, rows, fmt)


def schema(path: str | Path) -> str:
    """List every view of ``path`` with its columns and DuckDB types."""
    con = connect(path)
    try:
        out = []
        for v in views(con):
            cols = con.execute(f"DESCRIBE {v}").fetchall()
            out.append(f"{v}:")
            out.extend(f"  {c[0]}  {c[1]}" for c in cols)
        if not out:
            return f"{path}: no views (no tables written yet)"
        return "\n".join(out)
    finally:
        con.close()

"""DuckDB views over a run: path resolution, views, formats, schema, docs/queries.md, CLI."""

from __future__ import annotations

import csv
import io
import json
import re
import warnings
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from satp.eval import metrics as M
from satp.cli import app
from satp.io import write_json
from satp.query import VIEWS, connect, query, resolve, schema, views
from tests._report_fake import SA, make_fake_run

DOCS = Path(__file__).resolve().parents[1] / "docs" / "queries.md"


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    return make_fake_run(tmp_path_factory.mktemp("q") / "fake", n_samples=30)


def _views(path) -> list[str]:
    con = connect(path)
    try:
        return views(con)
    finally:
        con.close()


# written by satp evaluate (test_sets.parquet: the fake run writes its metrics itself) and satp calibrate (the
# rest), which the fake run has not run
CAL = ("test_sets", "bounds", "coverage", "alarms", "slices")


def test_views_per_kind_of_path(fake, tmp_path):
    assert _views(fake) == [v for v in VIEWS if v not in CAL]
    assert _views(fake / "run") == [v for v in VIEWS if v not in CAL]  # sees its data via run.json's relative data_dir
    assert _views(fake / "data") == ["tracks", "tracks_2hz", "windows", "samples"]
    assert resolve(fake) == (fake / "data", fake / "run")
    # absolute data_dir; a run without run.json sees only its own tables
    run2 = tmp_path / "run2"
    (run2 / "predictions").mkdir(parents=True)
    for f in (fake / "run" / "predictions").glob("*.parquet"):
        (run2 / "predictions" / f.name).write_bytes(f.read_bytes())
    assert _views(run2) == ["predictions"]
    write_json(run2 / "run.json", {"data_dir": str((fake / "data").resolve())})
    assert _views(run2) == ["tracks", "tracks_2hz", "windows", "samples", "predictions"]


def test_bad_paths_name_the_problem(fake, tmp_path):
    with pytest.raises(FileNotFoundError, match="no such directory"):
        resolve(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="not a data directory"):
        resolve(tmp_path / "empty")
    bad = tmp_path / "badrun"
    bad.mkdir()
    write_json(bad / "run.json", {"data_dir": "../missing"})
    with pytest.raises(FileNotFoundError, match="data_dir '../missing' does not exist"):
        resolve(bad)
    with pytest.raises(ValueError, match="views: tracks.*nope"):
        query(fake, "SELECT * FROM nope")
    with pytest.raises(ValueError, match="unknown format"):
        query(fake, "SELECT 1", "xml")


def test_counts_match_the_files(fake):
    pred = pl.concat([pl.read_parquet(p) for p in sorted((fake / "run" / "predictions").glob("*.parquet"))])
    out = json.loads(query(fake, "SELECT method, count(*) AS n, sum(err) AS s FROM predictions GROUP BY 1 ORDER BY 1", "json"))
    want = pred.group_by("method").agg(pl.len().alias("n"), pl.col("err").sum().alias("s")).sort("method")
    assert [r["method"] for r in out] == want["method"].to_list()
    assert [r["n"] for r in out] == want["n"].to_list()
    np.testing.assert_allclose([r["s"] for r in out], want["s"].to_numpy(), rtol=1e-12)
    idx = pl.read_parquet(fake / "data" / "windows" / "index.parquet")
    assert json.loads(query(fake, "SELECT count(*) AS n FROM windows", "json")) == [{"n": idx.height}]
    # hive partition columns are strings (the fake tracks hold sind samples only)
    rows = json.loads(query(fake, "SELECT DISTINCT typeof(dataset) t, typeof(record) r, dataset FROM tracks", "json"))
    assert rows == [{"t": "VARCHAR", "r": "VARCHAR", "dataset": "sind"}]


def test_formats(fake):
    sql = "SELECT method, params, ms_per_frame FROM efficiency ORDER BY params, method"
    e = pl.read_parquet(fake / "run" / "efficiency.parquet").sort("params", "method")
    rows = list(csv.reader(io.StringIO(query(fake, sql, "csv"))))
    assert rows[0] == ["method", "params", "ms_per_frame"]
    assert [r[0] for r in rows[1:]] == e["method"].to_list()
    assert [float(r[2]) for r in rows[1:]] == e["ms_per_frame"].to_list()
    table = query(fake, sql, "table").splitlines()
    assert re.match(r"method\s+\| params\s+\| ms_per_frame", table[0])
    assert table[-1] == f"({e.height} rows)" and len(table) == e.height + 3
    assert json.loads(query(fake, sql, "json"))[0] == {
        "method": e["method"][0], "params": e["params"][0], "ms_per_frame": e["ms_per_frame"][0]}


def test_schema_lists_views_and_columns(fake):
    text = schema(fake)
    heads = [l[:-1] for l in text.splitlines() if not l.startswith(" ")]
    assert heads == [v for v in VIEWS if v not in CAL]
    block = text.split("predictions:\n")[1].split("\ndiagnostics:")[0]
    cols = [l.split()[0] for l in block.splitlines()]
    assert cols == [c["name"] for c in json.loads((Path(__file__).resolve().parents[1] / "schemas" / "predictions.json").read_text())["columns"]]


def test_calibrate_views(tmp_path):
    from satp.contracts import schemas as S

    run = tmp_path / "run"
    run.mkdir()
    write_json(run / "run.json", {"version": 2})  # a run without a data folder
    for t in CAL:  # empty tables with the schemas satp calibrate writes
        pl.DataFrame(schema=S.load(t).polars_schema()).write_parquet(run / f"{t}.parquet")
    assert _views(run) == list(CAL)
    cols = [l.split()[0] for l in schema(run).split("coverage:\n")[1].split("\nalarms:")[0].splitlines()]
    assert cols == S.load("coverage").names


def _doc_queries() -> list[str]:
    return re.findall(r"```sql\n(.*?)```", DOCS.read_text(), flags=re.S)


def _agents(fake) -> pl.DataFrame:
    p = pl.read_parquet(fake / "run" / "predictions" / "predictor__default.parquet").filter(pl.col("step") == 1)
    d = pl.read_parquet(fake / "run" / "diagnostics" / f"sa__{SA}.parquet").filter(pl.col("step") == 1)
    return p.join(d.select("sample_id", "slot", "score_ade", "score_fde"), on=["sample_id", "slot"])


def test_docs_queries_run_and_are_right(fake):
    qs = _doc_queries()
    assert len(qs) == 5
    top, per_track, per_record, by_group, table1 = (json.loads(query(fake, q, "json")) for q in qs)
    a = _agents(fake).sort("fde", "sample_id", "slot", descending=[True, False, False]).head(20)
    assert len(top) == 20
    assert [(r["sample_id"], r["slot"]) for r in top] == list(zip(a["sample_id"], a["slot"]))
    np.testing.assert_allclose([r["est_fde_m"] for r in top], a["score_fde"].round(3).to_numpy())
    # one row per track: its worst window (the first query repeats a track's neighbouring windows)
    w = (_agents(fake).sort("fde", "sample_id", descending=[True, False])
         .unique(["dataset", "record", "track_id"], keep="first", maintain_order=True)
         .sort(["fde", "dataset", "record", "track_id"], descending=[True, False, False, False]).head(20))
    assert [(r["dataset"], r["record"], r["track_id"], r["sample_id"]) for r in per_track] == \
        list(zip(w["dataset"], w["record"], w["track_id"], w["sample_id"]))
    assert len({(r["dataset"], r["record"], r["track_id"]) for r in per_track}) == len(per_track)
    # SAS per record in SQL == satp.eval.metrics.sas
    ag = _agents(fake)
    assert len(per_record) == ag["record"].n_unique()
    for r in per_record:
        g = ag.filter((pl.col("dataset") == r["dataset"]) & (pl.col("record") == r["record"]))
        assert r["n"] == g.height
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            want = M.sas(g["fde"].to_numpy(), g["score_fde"].to_numpy())
        assert r["aucoc_m"] == pytest.approx(M.aucoc(g["fde"].to_numpy(), g["score_fde"].to_numpy()), rel=1e-9)
        assert r["sas_fde"] == pytest.approx(want, rel=1e-9)
    # error by group and horizon == polars
    p = pl.read_parquet(fake / "run" / "predictions" / "predictor__default.parquet")
    want = p.group_by("agent_group", "step").agg(pl.col("err").mean().round(3), pl.len().alias("n")).sort("agent_group", "step")
    assert [(r["agent_group"], r["step"], r["n"]) for r in by_group] == list(zip(want["agent_group"], want["step"], want["n"]))
    np.testing.assert_allclose([r["mean_err_m"] for r in by_group], want["err"].to_numpy(), atol=1e-3 + 1e-9)
    m = pl.read_parquet(fake / "run" / "metrics.parquet").filter((pl.col("paper_table") == "I") & (pl.col("agent_group") == "all"))
    assert len(table1) == m.height


def test_sql_sas_handles_tied_scores(tmp_path):
    """The docs' per-record SQL equals satp.eval.metrics on scores with many ties (ReLU zeros)."""
    import duckdb

    rng = np.random.default_rng(3)
    e = rng.gamma(2.0, 1.0, 200)
    s = np.where(rng.random(200) < 0.4, 0.0, np.round(e + rng.normal(0, 1, 200), 1))
    sql = _doc_queries()[2]
    body = sql.split("),\nt AS", 1)[1]
    con = duckdb.connect()
    con.register("a0", pl.DataFrame({"dataset": "x", "record": "r", "e": e, "s": s}).to_arrow())
    got = con.execute("WITH a AS (SELECT * FROM a0),\nt AS" + body).fetchall()
    assert got[0][-1] == pytest.approx(M.sas(e, s), rel=1e-9)


def test_cli(fake):
    r = CliRunner().invoke(app, ["query", str(fake), "SELECT count(*) AS n FROM metrics", "--format", "csv"])
    assert r.exit_code == 0, r.output
    assert r.output.splitlines() == ["n", str(pl.read_parquet(fake / "run" / "metrics.parquet").height)]
    r = CliRunner().invoke(app, ["query", str(fake / "data"), "--schema"])
    assert r.exit_code == 0 and r.output.startswith("tracks:")
    r = CliRunner().invoke(app, ["query", str(fake), "SELECT * FROM nope"])
    assert r.exit_code == 2


def test_a_file_is_named_as_a_file_with_the_folder_expected(fake, tmp_path):
    """`satp query FILE` (issue 34): it says the path is a file and which folder to give instead."""
    f = next((fake / "data" / "tracks").rglob("*.parquet"))
    with pytest.raises(FileNotFoundError, match="is a file, not a folder") as e:
        resolve(f)
    assert str((fake / "data").resolve()) in str(e.value) and "data directory" in str(e.value)
    loose = tmp_path / "x.csv"
    loose.write_text("a\n")
    with pytest.raises(FileNotFoundError, match=f"is a file, not a folder.*e.g. {tmp_path}"):
        resolve(loose)

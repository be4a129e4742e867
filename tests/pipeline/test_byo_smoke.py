"""Bring your own predictor on the smoke run (issue 32): an imported predictor goes through floors, the SA
variants, evaluate, calibrate and report with no code change, beside the built-in ones.

The worked example of docs/byo_predictor.md (constant acceleration in polars) is run as written.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import polars as pl

from satp.stages.floors import FLOORS
import pytest
from typer.testing import CliRunner

from satp.cli import app
from satp.contracts import schemas
from satp.contracts.layout import RunLayout

DOC = Path(__file__).resolve().parents[2] / "docs" / "byo_predictor.md"


@pytest.fixture(scope="module")
def smoke(smoke_copy):
    return smoke_copy


def test_the_config_form_assessed_a_python_predictor_like_the_builtin_one(smoke):
    out, res = smoke
    assert not res or res["status"]["predictors"] == "ran"  # res is {} with SATP_TEST_SMOKE_OUT (conftest.py)
    sub = RunLayout(out / "run").imported("cv_python")
    m = pl.read_parquet(RunLayout(sub).metrics)
    t1 = m.filter(pl.col("paper_table") == "I")
    # every floor (the strongest, floor_gbt, included) is the bar for an imported predictor too
    assert set(t1["method"]) == {"sa", *FLOORS}
    assert set(t1["dataset"]) == {"sind", "interaction"}
    for t in ("bounds", "coverage", "alarms", "slices"):
        df = pl.read_parquet(sub / f"{t}.parquet")
        schemas.load(t).validate(df, source=t)
        assert df.height > 0, t
    html = (sub / "report" / "index.html").read_text()
    assert "<h1>cv_python: self-awareness report (imported predictor)</h1>" in html
    main = (out / "report" / "index.html").read_text()
    assert "Predictors side by side" in main and ">cv_python</th>" in main


def test_status_lists_the_further_predictors_tables(smoke):
    from satp.pipeline.status import format_status, status

    out, _ = smoke
    sub = RunLayout(out / "run").imported("cv_python")
    [cv] = [p for p in status(out)["predictors"] if p["name"] == "cv_python"]
    for kind in ("predictions", "diagnostics"):
        files = sorted(f.name for f in (sub / kind).glob("*.parquet"))
        assert files and [r["file"] for r in cv[kind]] == files
        assert all(r["rows"] == pl.scan_parquet(sub / kind / r["file"]).select(pl.len()).collect().item()
                   for r in cv[kind])
    lines = format_status(status(out)).splitlines()
    assert any(x.startswith("diagnostics of predictor cv_python: ") and "sa/concat-lstm-distance (" in x
               for x in lines)


def _doc_example() -> str:
    code = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    ex = [c for c in code if "write_parquet(\"ca.parquet\")" in c]
    assert len(ex) == 1
    return ex[0]


def test_worked_example_export_constant_acceleration_import_report(smoke, tmp_path, monkeypatch):
    out, _ = smoke
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(app, ["export-targets", str(out), "--out", "targets.parquet"])
    assert r.exit_code == 0, r.output
    exec(compile(_doc_example(), str(DOC), "exec"), {})
    ca = pl.read_parquet("ca.parquet")
    assert ca.columns == ["dataset", "record", "track_id", "t0_ms", "step", "pred_x", "pred_y"]
    before = {p.name for p in (out / "run").iterdir()}
    r = CliRunner().invoke(app, ["import-predictions", str(out), "ca.parquet", "--name", "const-accel", "--quiet"])
    assert r.exit_code == 0, r.output
    sub = RunLayout(out / "run").imported("const-accel")
    assert r.output.strip().splitlines()[-1] == f"report: {sub / 'report' / 'index.html'}"
    assert {p.name for p in (out / "run").iterdir()} == before  # predictors/ held cv_python already
    assert (sub / "coverage.parquet").exists() and (sub / "alarms.parquet").exists()
    assert "const-accel: self-awareness report" in (sub / "report" / "index.html").read_text()
    r = CliRunner().invoke(app, ["query", str(out), "SELECT predictor, round(ade, 6) FROM predictor_summary "
                                 "WHERE split = 'test' ORDER BY predictor", "--format", "csv"])
    assert r.exit_code == 0, r.output
    rows = dict(line.split(",") for line in r.output.strip().splitlines()[1:])
    assert set(rows) == {"predictor", "cv", "cv_python", "const-accel"}
    assert rows["cv_python"] == rows["cv"]
    r = CliRunner().invoke(app, ["query", str(out), "SELECT DISTINCT predictor FROM predictor_metrics ORDER BY 1",
                                 "--format", "csv"])
    assert r.output.strip().splitlines()[1:] == ["const-accel", "cv_python", "predictor"]


def test_a_graph_feature_variant_is_skipped_with_a_note(smoke):
    from satp.pipeline.predictors import assess_predictor

    out, _ = smoke
    res = assess_predictor(out / "run", "cv_python", sa_variants=[{"fusion": "gf", "epochs": 1}], floors=False,
                           report_dir="", quiet=True)
    assert res["sa"] == [] and res["report"] is None
    assert res["notes"] == ["[cv_python] SA variant gf-lstm-distance skipped: it reads only the predictor's graph "
                            "feature, and satp.models.cv:ConstantVelocity has no feature columns"]


def test_a_predictor_is_imported_afresh_only_when_its_source_changed(smoke, tmp_path, monkeypatch):
    """The predictors stage (satp.pipeline.predictors.add_predictors) keeps a predictor's folder while its source
    manifest matches (module, kwargs, windows, code), and replaces it when the source changed; a file source's key
    follows the file's bytes."""
    from satp.io import read_json
    from satp.pipeline import predictors as P

    out, _ = smoke
    run = tmp_path / "out" / "run"  # cv_python's folder beside the smoke run's data (run.json: ../data)
    run.mkdir(parents=True)
    (tmp_path / "out" / "data").symlink_to(out / "data")
    shutil.copy(out / "run" / "run.json", run)
    sub = RunLayout(run).imported("cv_python")
    shutil.copytree(RunLayout(out / "run").imported("cv_python"), sub)
    assessed: list[str] = []
    monkeypatch.setattr(P, "assess_predictor", lambda run_dir, name, **kw: assessed.append(name) or {})
    gbt = sub / "diagnostics" / "floor_gbt__default.parquet"
    table = {"cv_python": {"source": "satp.models.cv:ConstantVelocity"}}
    P.add_predictors(run, table, tmp_path, quiet=True)  # the smoke run's own source: kept
    assert gbt.exists() and assessed == ["cv_python"]
    assert not (sub / "report").exists()  # what the assessment rebuilds and no manifest keeps: removed first
    table["cv_python"]["kwargs"] = {"future": 6}  # the same predictions, another source: imported afresh
    P.add_predictors(run, table, tmp_path, quiet=True)
    assert not gbt.exists() and assessed == ["cv_python"] * 2
    assert read_json(sub / P.SOURCE_MANIFEST)["params"] == {"source": "satp.models.cv:ConstantVelocity",
                                                           "kwargs": {"future": 6}}
    f = tmp_path / "p.parquet"
    keys = []
    for body in (b"a", b"a", b"b"):
        f.write_bytes(body)
        keys.append(P.source_manifest(run, {"source": "file", "path": str(f)}, f)["key"])
    assert keys[0] == keys[1] != keys[2]


"""The real benchmark's pipeline on three real INTERACTION GL recordings (skipped when the data is absent).

Three recordings of ``../shared/data/interaction_full`` (DR_USA_Intersection_GL 000 train, 001 val,
002 test), with the quick config's settings (pipeline/interaction_gl_quick.toml) and tiny budgets:
ingest -> windows -> predictor (one short epoch) -> cache -> one SA variant -> floors -> metrics ->
report. Checks the row accounting of every file against the CSV itself, that the record names keep
the scenario, and that every query view the run has answers.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import polars as pl
import pytest

from satp.pipeline.runner import run_pipeline
from satp.query import connect, views

REPO = Path(__file__).resolve().parent.parent
#: ../shared/data beside the repository (as tests/test_real_samples.py finds it); SATP_SHARED_DATA
#: points a checkout elsewhere (a git worktree) at the same folder
SHARED = Path(os.environ.get("SATP_SHARED_DATA", REPO.parent / "shared" / "data"))
GL = SHARED / "interaction_full" / "recorded_trackfiles" / "DR_USA_Intersection_GL"
pytestmark = pytest.mark.skipif(not GL.is_dir(), reason=f"{GL} not present")

RECORDS = {"DR_USA_Intersection_GL_000": "train", "DR_USA_Intersection_GL_001": "val",
           "DR_USA_Intersection_GL_002": "test"}
CONFIG = """
[run]
name = "real_gl_test"
seed = 0
device = "cpu"

[ingest]
interaction = "{raw}"

[resample]
hz = 2.0
max_gap = 0.5

[windows]
history = 6
future = 6
stride = 8
max_agents = 40

[windows.splits]
test_only = []
records = {records}

[predictor]
epochs = 1
batch_size = 16
lr = 0.003

[cache]

[sa]
epochs = 1
batch_size = 128
lr = 0.001
variants = [{{ fusion = "concat", estimator = "lstm", label = "distance", frame = "agent", kinematics = true }}]

[floors]
methods = ["floor_speed", "floor_accel", "floor_path", "floor_fitted"]

[evaluate]
n_boot = 5

[report]
title = "three GL recordings"
"""


@pytest.fixture(scope="module")
def gl_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("gl")
    raw = root / "raw" / "recorded_trackfiles" / "DR_USA_Intersection_GL"
    raw.mkdir(parents=True)
    for rec in RECORDS:
        shutil.copyfile(GL / f"vehicle_tracks_{rec[-3:]}.csv", raw / f"vehicle_tracks_{rec[-3:]}.csv")
    recs = "{ " + ", ".join(f'{k} = "{v}"' for k, v in RECORDS.items()) + " }"
    cfg = root / "gl.toml"
    cfg.write_text(CONFIG.format(raw=(root / "raw").as_posix(), records=recs))
    out = root / "out"
    res = run_pipeline(cfg, out, quiet=True)
    return root / "raw", out, res


def test_rows_read_are_written_plus_rejected_per_file(gl_run):
    raw, out, res = gl_run
    assert res["status"]["report"] == "ran" and (out / "report" / "index.html").stat().st_size > 10_000
    rep = json.loads((out / "data" / "ingest_report.json").read_text())
    files = {v["path"]: v for v in rep["files"].values()}
    assert sorted(files) == [f"recorded_trackfiles/DR_USA_Intersection_GL/vehicle_tracks_{r[-3:]}.csv" for r in RECORDS]
    con = connect(out)
    written = dict(con.execute("SELECT record, count(*) FROM tracks GROUP BY 1").fetchall())
    for path, f in files.items():
        csv_rows = pl.scan_csv(raw / path).select(pl.len()).collect().item()
        assert f["rows_read"] == csv_rows == f["rows_written"] + f["rows_rejected"]
        assert written[f["record"]] == f["rows_written"]
    assert set(written) == set(RECORDS)  # the record name keeps the scenario


def test_every_view_answers_and_the_splits_are_the_records(gl_run):
    _, out, _ = gl_run
    con = connect(out)
    have = views(con)
    assert set(have) == {"tracks", "tracks_2hz", "windows", "samples", "predictions", "diagnostics", "metrics"}
    for v in have:
        assert con.execute(f"SELECT count(*) FROM {v}").fetchone()[0] > 0, v
    split = dict(con.execute("SELECT DISTINCT record, split FROM samples").fetchall())
    assert split == RECORDS
    methods = {r[0] for r in con.execute("SELECT DISTINCT method FROM diagnostics").fetchall()}
    assert {"sa", "floor_speed", "floor_accel", "floor_path", "floor_fitted"} <= methods
    n = con.execute("SELECT count(*) FROM metrics WHERE method = 'sa' AND split = 'test'").fetchone()[0]
    assert n > 0


OF = SHARED / "interaction" / "recorded_trackfiles" / "DR_DEU_Roundabout_OF"


@pytest.mark.skipif(not OF.is_dir(), reason=f"{OF} not present")
def test_assess_goes_through_on_a_roundabout_never_trained_on(gl_run, tmp_path):
    """`satp assess` of the GL-trained run on DR_DEU_Roundabout_OF (other geometry, pedestrians and cyclists
    the run never saw) with the run's own settings: every view answers, the new agent group is scored."""
    from satp.pipeline.assess import assess

    _, out, _ = gl_run
    res = assess(out, OF, "interaction", tmp_path / "of", quiet=True)
    assert res["status"]["report"] == "ran" and Path(res["report"]).stat().st_size > 10_000
    con = connect(tmp_path / "of")
    for v in ("tracks", "samples", "predictions", "diagnostics", "metrics"):
        assert con.execute(f"SELECT count(*) FROM {v}").fetchone()[0] > 0, v
    assert {r[0] for r in con.execute("SELECT DISTINCT split FROM samples").fetchall()} == {"test"}
    assert {r[0] for r in con.execute("SELECT DISTINCT location FROM samples").fetchall()} == {"DR_DEU_Roundabout_OF"}
    groups = {r[0] for r in con.execute("SELECT DISTINCT agent_group FROM diagnostics WHERE method = 'sa'").fetchall()}
    assert "pedestrian" in groups


def test_per_test_set_tool_equals_evaluate_on_one_location(gl_run):
    """tools/test_sets.py groups by location what `satp evaluate` groups by dataset: with one test
    location (GL 002) its SAS and mean errors are the metrics table's."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("test_sets", REPO / "tools" / "test_sets.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    _, out, _ = gl_run
    got = tool.sas_by_location(out / "run", out / "data", n_boot=0)
    assert set(got["dataset"]) == {"DR_USA_Intersection_GL"}
    want = pl.read_parquet(out / "run" / "metrics.parquet").filter(
        (pl.col("paper_table") == "I") & (pl.col("agent_group") == "all") & pl.col("error_kind").is_in(["ade", "fde"]))
    key = ["method", "variant", "error_kind"]
    j = got.select(*key, "n", "sas", "mean_error").join(want.select(*key, "n", "sas", "mean_error"), on=key)
    assert j.height == want.height > 0
    assert (j["n"] == j["n_right"]).all() and (j["sas"] == j["sas_right"]).all()
    assert (j["mean_error"] == j["mean_error_right"]).all()
    traj = tool.trajectory_errors(out / "run", out / "data")
    assert set(traj["method"]) == {"predictor", "cv"} and set(traj["location"]) == {"DR_USA_Intersection_GL"}
    con = connect(out)
    n = con.execute("SELECT count(DISTINCT (sample_id, slot)) FROM predictions WHERE split = 'test' "
                    "AND method = 'predictor'").fetchone()[0]
    assert traj.filter(pl.col("method") == "predictor")["agents"].item() == n

"""The real benchmark's pipeline on three real INTERACTION GL recordings (skipped when the data is absent).

Five recordings of ``../shared/data/interaction_full`` (DR_USA_Intersection_GL 000 train, 001 val,
054 calib, 002 test; DR_USA_Intersection_EP0 007 test), with the quick config's settings
(pipeline/interaction_gl_quick.toml: its two test sets, GL and EP0) and tiny budgets: ingest -> windows
-> predictor (one short epoch) -> cache -> one SA variant -> floors -> metrics -> calibrate -> report.
Checks the row accounting of every file against the CSV itself, that the record names keep the
scenario, that every query view the run has answers, and that both test sets are reported one by one.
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
TRACKS = SHARED / "interaction_full" / "recorded_trackfiles"
GL, EP0 = TRACKS / "DR_USA_Intersection_GL", TRACKS / "DR_USA_Intersection_EP0"
pytestmark = pytest.mark.skipif(not (GL.is_dir() and EP0.is_dir()), reason=f"{GL} or {EP0} not present")

RECORDS = {"DR_USA_Intersection_GL_000": "train", "DR_USA_Intersection_GL_001": "val",
           "DR_USA_Intersection_GL_054": "calib", "DR_USA_Intersection_GL_002": "test",
           "DR_USA_Intersection_EP0_007": "test"}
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

[evaluate.test_sets]
GL = {{ location = "DR_USA_Intersection_GL" }}
EP0 = {{ location = "DR_USA_Intersection_EP0" }}

[calibrate]
alphas = [0.1]
bounds_alphas = [0.1]
n_boot = 5

[report]
title = "three GL recordings"
"""


@pytest.fixture(scope="module")
def gl_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("gl")
    for rec in RECORDS:  # <scenario>_<NNN>
        raw = root / "raw" / "recorded_trackfiles" / rec[:-4]
        raw.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(TRACKS / rec[:-4] / f"vehicle_tracks_{rec[-3:]}.csv", raw / f"vehicle_tracks_{rec[-3:]}.csv")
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
    assert sorted(files) == sorted(f"recorded_trackfiles/{r[:-4]}/vehicle_tracks_{r[-3:]}.csv" for r in RECORDS)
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
    assert set(have) == {"tracks", "tracks_2hz", "windows", "samples", "predictions", "diagnostics", "test_sets",
                         "metrics", "bounds", "coverage", "alarms", "slices"}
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


def test_both_test_sets_are_reported_one_by_one(gl_run):
    """[evaluate.test_sets] GL / EP0: metrics, trajectories, coverage and the report's verdict per test set; the GL
    set's metrics are `compute_metrics` over the GL test windows alone, exactly; GL is calibrated in distribution
    (calib is a GL recording), EP0 is a shift set."""
    from satp.eval.evaluate import compute_metrics, load_joined, trajectory_errors

    _, out, _ = gl_run
    run = out / "run"
    con = connect(out)
    m = pl.read_parquet(run / "metrics.parquet").filter(
        (pl.col("paper_table") == "I") & (pl.col("agent_group") == "all") & pl.col("error_kind").is_in(["ade", "fde"]))
    assert set(m.select("dataset", "test_set").unique().rows()) == {("interaction", "GL"), ("interaction", "EP0")}
    for name, loc in (("GL", "DR_USA_Intersection_GL"), ("EP0", "DR_USA_Intersection_EP0")):
        ids = [r[0] for r in con.execute(  # the evaluated windows: test windows with a diagnosed agent
            "SELECT DISTINCT sample_id FROM diagnostics JOIN samples USING (sample_id) WHERE diagnostics.split = 'test' "
            f"AND location = '{loc}'").fetchall()]
        assert ids and sorted(ids) == sorted(r[0] for r in con.execute(
            f"SELECT sample_id FROM test_sets WHERE test_set = '{name}'").fetchall())
        assert con.execute("SELECT count(*) FROM samples WHERE split = 'test' AND n_targets > 0 AND sample_id NOT IN "
                           "(SELECT sample_id FROM test_sets)").fetchone()[0] == 0  # no evaluated window left out
        alone = compute_metrics(load_joined(run).filter(pl.col("sample_id").is_in(ids)), n_boot=0)
        key = ["paper_table", "method", "variant", "error_kind", "agent_group"]
        j = m.filter(pl.col("test_set") == name).join(alone, on=key, suffix="_alone")
        assert j.height == m.filter(pl.col("test_set") == name).height > 0
        for c in ("n", "sas", "aucoc", "mean_error"):
            assert (j[c] == j[f"{c}_alone"]).all(), (name, c)
        n = con.execute("SELECT count(DISTINCT (p.sample_id, p.slot)) FROM predictions p JOIN samples s USING "
                        f"(sample_id) WHERE p.split = 'test' AND p.method = 'predictor' AND s.location = '{loc}'"
                        ).fetchone()[0]
        tr = trajectory_errors(run).filter(pl.col("test_set") == name)
        assert set(tr["method"]) == {"predictor", "cv"} and (tr["n"] == n).all()
    cov = pl.read_parquet(run / "coverage.parquet").filter(pl.col("method") != "constant")
    assert dict(cov.select("test_set", "shift").unique().rows()) == {"GL": False, "EP0": True}
    html = (out / "report" / "index.html").read_text()
    for text in ("GL (test), SAS ADE", "EP0 (test), SAS FDE", "GL (test), the predictor&#x27;s trajectories",
                 "Conformal coverage, GL (in distribution)", "Conformal coverage, EP0 (shift set"):
        assert text in html, text
    assert html.index("GL (test), SAS ADE") < html.index("EP0 (test), SAS ADE")  # the order of the config

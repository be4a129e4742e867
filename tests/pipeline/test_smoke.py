"""The real pipeline end to end on pipeline/smoke.toml (synthetic data, every stage).

Covers issue 10's caching rules on the real stages: a second run recomputes
nothing; a changed self-awareness parameter re-runs stage 2 onward and nothing
upstream; a run killed with SIGKILL during predictor training resumes and ends
with exactly the result of an uninterrupted run; `satp query OUT` sees every view.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time

import polars as pl
import pytest
import torch

from satp.contracts.layout import RunLayout
from satp.io import file_hash, read_json
from satp.pipeline.runner import PIPELINE_DIR, run_pipeline
from satp.stages.floors import FLOORS

SMOKE = PIPELINE_DIR / "smoke.toml"


@pytest.fixture(scope="module")
def smoke_run(smoke_copy):
    """A copy of the session's smoke run (tests/conftest.py): these tests re-run and change it."""
    return smoke_copy


def test_every_stage_ran_and_wrote_its_outputs(smoke_run):
    out, res = smoke_run
    assert set(res["status"].values()) == {"ran"}  # smoke.toml enables every stage
    run = out / "run"
    for f in ("metrics.parquet", "efficiency.parquet", "predictions/predictor__default.parquet",
              "diagnostics/sa__concat-lstm-distance.parquet"):
        assert (run / f).exists(), f
    html = (out / "report" / "index.html").read_text()
    assert "<title>satp smoke run</title>" in html and "<h1>satp smoke run</h1>" in html  # [report] title
    m = pl.read_parquet(run / "metrics.parquet")
    t1 = m.filter(pl.col("paper_table") == "I")
    assert set(t1["method"]) == {"sa", "mu_nmap", "mu_entropy", "mc_dropout", "ensemble", "ae", "floor_speed",
                                 "floor_accel", "floor_path", "floor_fitted"}
    assert set(t1["dataset"]) == {"sind", "interaction"}
    log = (out / "run.log").read_text()
    assert "[predictor] done in" in log and "pipeline finished" in log


def test_second_run_recomputes_nothing(smoke_run):
    out, _ = smoke_run
    before = {p: file_hash(p) for p in (out / "run").rglob("*.parquet")}
    res = run_pipeline(SMOKE, out, quiet=True)
    assert {v for v in res["status"].values()} <= {"skipped", "disabled"}
    assert {p: file_hash(p) for p in (out / "run").rglob("*.parquet")} == before


def test_changed_sa_parameter_reruns_only_stage2_onward(smoke_run, tmp_path):
    """Nothing upstream of the SA module reruns; inside the predictors stage (satp.pipeline.predictors) the further
    predictor cv_python keeps its predictions and floors, whose inputs did not change, and retrains its SA variant
    with the new epochs; what is stale there (an SA variant the run does not train, a predictor the config does not
    name, a file no step owns) is removed, and the sub-run's metrics and calibration are those of its tables now."""
    out, _ = smoke_run
    cfg = tmp_path / "smoke_sa.toml"
    cfg.write_text(SMOKE.read_text().replace("[sa]\nepochs = 3", "[sa]\nepochs = 4"))
    pred = out / "run" / "predictor" / "best.pt"
    h_pred = file_hash(pred)
    sub = RunLayout(out / "run").imported("cv_python")
    kept = [sub / "cache" / "err.npy", sub / "cache" / "pred.npy", sub / "predictions" / "predictor__default.parquet",
            sub / "floors.manifest.json", *[sub / "diagnostics" / f"{m}__default.parquet" for m in FLOORS]]
    before = {p: (file_hash(p), p.stat().st_mtime_ns) for p in kept}
    recomputed = [sub / "sa" / "concat-lstm-distance" / "manifest.json", sub / "report" / "index.html"]
    old = {p: p.stat().st_mtime_ns for p in recomputed}
    stale = [sub / "sa" / "gone-lstm-distance", sub / "diagnostics" / "sa__gone-lstm-distance.parquet",
             out / "run" / "predictors" / "gone", sub / "report" / "stale.html", sub / "stale.parquet"]
    shutil.copytree(sub / "sa" / "concat-lstm-distance", stale[0])
    shutil.copy(sub / "diagnostics" / "sa__concat-lstm-distance.parquet", stale[1])
    shutil.copytree(sub / "cache", stale[2] / "cache")
    shutil.copy(sub / "predictor_source.json", stale[2])
    for p in stale[3:]:
        p.write_text("stale")
    res = run_pipeline(cfg, out, quiet=True)
    ran = {k for k, v in res["status"].items() if v == "ran"}
    assert ran == {"sa", "evaluate", "calibrate", "predictors", "replay", "bench", "report"}
    assert file_hash(pred) == h_pred
    assert {p: (file_hash(p), p.stat().st_mtime_ns) for p in kept} == before  # not rewritten
    assert all(p.stat().st_mtime_ns != old[p] for p in recomputed)
    assert read_json(recomputed[0])["params"]["train"]["epochs"] == 4
    assert [p for p in stale if p.exists()] == []
    tables = {str(p.relative_to(sub)): file_hash(p) for k in ("predictions", "diagnostics")
              for p in sorted((sub / k).glob("*.parquet"))}
    for made in ("metrics", "calibrate"):  # made from the tables there now (their manifests hash what they read)
        inputs = read_json(sub / f"{made}.manifest.json")["inputs"]
        assert {k: v for k, v in inputs.items() if k.startswith(("predictions/", "diagnostics/"))} == tables, made
    m = pl.read_parquet(sub / "metrics.parquet")
    assert set(m.filter(pl.col("method") == "sa")["variant"]) == {"concat-lstm-distance"}
    assert set(m["method"]) == {"sa", *FLOORS}


def test_query_sees_every_view(smoke_run):
    out, _ = smoke_run
    from satp.query import connect

    con = connect(out)
    views = {r[0] for r in con.execute("select view_name from duckdb_views() where not internal").fetchall()}
    assert {"tracks", "tracks_2hz", "windows", "predictions", "diagnostics", "metrics", "efficiency",
            "bounds", "coverage", "alarms", "slices"} <= views
    n_pred = con.execute("select count(*) from predictions where method = 'predictor'").fetchone()[0]
    assert n_pred == pl.read_parquet(out / "run" / "predictions" / "predictor__default.parquet").height


def test_kill_during_training_then_rerun_matches_uninterrupted(smoke_run, tmp_path):
    ref_out, _ = smoke_run
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "satp.cli", "run", str(SMOKE), "--out", str(out), "--until", "cache", "--quiet"]
    # same intra-op thread count as this process (float reductions depend on it)
    env = {**os.environ, "OMP_NUM_THREADS": str(torch.get_num_threads())}
    proc = subprocess.Popen(cmd, env=env)
    last = out / "run" / ".predictor.new" / "last.pt"  # training writes beside predictor/ until it finishes
    deadline = time.time() + 300
    while not last.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert last.exists(), "training never completed an epoch"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "manifests" / "predictor.json").exists()
    assert (out / "manifests" / "predictor.started").exists()
    res = run_pipeline(SMOKE, out, quiet=True, until="cache")
    assert res["status"]["predictor"] == "ran" and res["status"]["windows"] == "skipped"
    ref = ref_out / "run" / "predictions" / "predictor__default.parquet"
    got = out / "run" / "predictions" / "predictor__default.parquet"
    assert pl.read_parquet(got).equals(pl.read_parquet(ref))


# -- satp calibrate (issue 18) on the real smoke run -----------------------------------------------------
def test_calibrate_stage_writes_the_four_tables(smoke_run):
    from satp.contracts import schemas

    out, res = smoke_run
    assert res["status"]["calibrate"] == "ran"
    run = out / "run"
    for t in ("bounds", "coverage", "alarms", "slices"):
        df = pl.read_parquet(run / f"{t}.parquet")
        schemas.load(t).validate(df, source=t)
        assert df.columns == schemas.load(t).names and df.height > 0, t
    cov = pl.read_parquet(run / "coverage.parquet")
    methods = set(cov["method"])
    assert {"sa", "mu_nmap", "mu_entropy", "mc_dropout", "ensemble", "ae", "constant"} <= methods
    assert {"predictor", "cv", "mu", "mc_dropout", "ensemble"} <= set(cov.filter(pl.col("method") == "constant")["variant"])
    assert dict(cov.select("dataset", "shift").unique().rows()) == {"sind": False, "interaction": True}
    sl = pl.read_parquet(run / "slices.parquet").filter(pl.col("dataset") == "sind")
    assert {"all", "agent_group", "crossing", "violation", "maneuver"} == set(sl["slice_kind"])
    assert set(sl.filter(pl.col("slice_kind") == "maneuver")["slice"]) <= {"straight", "left", "right",
                                                                            "uturn_or_stationary"}
    html = (out / "report" / "index.html").read_text()
    assert "Guarantees and alarms" in html and "Operating points" in html and "Scenario slices" in html
    assert "does not hold under distribution shift" in html


def test_calibrate_coverage_recomputed_in_sql(smoke_run):
    import math

    import duckdb
    import numpy as np

    out, _ = smoke_run
    run = out / "run"
    con = duckdb.connect()
    per_agent = f"""
        SELECT d.split, d.sample_id, d.slot, max(p.err / greatest(d.est, 1e-3)) AS score,
               list(p.err ORDER BY d.step) AS err, list(greatest(d.est, 1e-3) ORDER BY d.step) AS est
        FROM read_parquet('{run}/diagnostics/sa__concat-lstm-distance.parquet') d
        JOIN read_parquet('{run}/predictions/predictor__default.parquet') p
          USING (sample_id, slot, step)
        WHERE d.dataset = 'sind' AND d.split IN ('calib', 'test')
        GROUP BY ALL ORDER BY d.split, d.sample_id, d.slot"""
    rows = con.execute(per_agent).fetchall()
    cal = np.sort([r[3] for r in rows if r[0] == "calib"])
    test = [r for r in rows if r[0] == "test"]
    cov = pl.read_parquet(run / "coverage.parquet")
    for alpha in (0.1, 0.2, 0.3, 0.5):
        k = math.ceil((len(cal) + 1) * (1 - alpha) - 1e-9)
        q = cal[k - 1]
        covered = np.mean([all(e <= q * s for e, s in zip(r[4], r[5])) for r in test])
        radius = np.mean([q * s for r in test for s in r[5]])
        row = cov.filter((pl.col("method") == "sa") & (pl.col("variant") == "concat-lstm-distance")
                         & (pl.col("dataset") == "sind") & (pl.col("alpha") == alpha) & (pl.col("mode") == "joint")
                         & (pl.col("calibration") == "global") & (pl.col("agent_group") == "all")).row(0, named=True)
        assert row["n_calib"] == len(cal) and row["n"] == len(test)
        assert row["joint_coverage"] == covered
        assert abs(row["mean_radius"] - radius) < 1e-9 * radius


def test_calibrate_refuses_rows_the_trainers_used(smoke_run, tmp_path):
    import shutil

    from satp.eval.calibrate import calibrate
    from satp.io import read_json, write_json

    out, _ = smoke_run
    for split in ("train", "val"):
        with pytest.raises(ValueError, match=rf"split '{split}' was used to train or select predictor"):
            calibrate(out / "run", calib_split=split)
    # a copy of the run whose predictor recorded syn_5 (today's calib record) as a training record
    run = tmp_path / "run"
    for sub in ("predictions", "diagnostics"):
        shutil.copytree(out / "run" / sub, run / sub)
    for cfg in [out / "run" / "predictor" / "config.json", *(out / "run" / "sa").glob("*/config.json")]:
        dst = run / cfg.relative_to(out / "run")
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(cfg, dst)
    calibrate(run, data_dir=out / "data", n_boot=0, alphas=[0.1])  # unchanged: accepted
    c = read_json(run / "predictor" / "config.json")
    assert c["windows_meta"]["assignment"]["sind/syn_5"] == "calib"
    c["windows_meta"]["assignment"]["sind/syn_5"] = "train"
    write_json(run / "predictor" / "config.json", c)
    with pytest.raises(ValueError, match=r"overlap data the predictor was trained on.*sind/syn_5"):
        calibrate(run, data_dir=out / "data", n_boot=0, alphas=[0.1])

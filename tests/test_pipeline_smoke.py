"""The real pipeline end to end on pipeline/smoke.toml (synthetic data, every stage).

Covers issue 10's caching rules on the real stages: a second run recomputes
nothing; a changed self-awareness parameter re-runs stage 2 onward and nothing
upstream; a run killed with SIGKILL during predictor training resumes and ends
with exactly the result of an uninterrupted run; `satp query OUT` sees every view.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import polars as pl
import pytest
import torch

from satp.io import file_hash
from satp.pipeline import PIPELINE_DIR, run_pipeline

SMOKE = PIPELINE_DIR / "smoke.toml"


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke") / "out"
    res = run_pipeline(SMOKE, out, quiet=True)
    return out, res


def test_every_stage_ran_and_wrote_its_outputs(smoke_run):
    out, res = smoke_run
    assert set(res["status"].values()) == {"ran"}  # smoke.toml enables every stage
    run = out / "run"
    for f in ("metrics.parquet", "efficiency.parquet", "predictions/predictor__default.parquet",
              "diagnostics/sa__concat-lstm-distance.parquet"):
        assert (run / f).exists(), f
    assert (out / "report" / "index.html").exists()
    m = pl.read_parquet(run / "metrics.parquet")
    t1 = m.filter(pl.col("paper_table") == "I")
    assert set(t1["method"]) == {"sa", "mu_nmap", "mu_entropy", "mc_dropout", "ensemble", "ae"}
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
    out, _ = smoke_run
    cfg = tmp_path / "smoke_sa.toml"
    cfg.write_text(SMOKE.read_text().replace("[sa]\nepochs = 3", "[sa]\nepochs = 4"))
    pred = out / "run" / "predictor" / "best.pt"
    h_pred = file_hash(pred)
    res = run_pipeline(cfg, out, quiet=True)
    ran = {k for k, v in res["status"].items() if v == "ran"}
    assert ran == {"sa", "evaluate", "bench", "report"}
    assert file_hash(pred) == h_pred


def test_query_sees_every_view(smoke_run):
    out, _ = smoke_run
    from satp.query import connect

    con = connect(out)
    views = {r[0] for r in con.execute("select view_name from duckdb_views() where not internal").fetchall()}
    assert {"tracks", "tracks_2hz", "windows", "predictions", "diagnostics", "metrics", "efficiency"} <= views
    n_pred = con.execute("select count(*) from predictions where method = 'predictor'").fetchone()[0]
    assert n_pred == pl.read_parquet(out / "run" / "predictions" / "predictor__default.parquet").height


def test_kill_during_training_then_rerun_matches_uninterrupted(smoke_run, tmp_path):
    ref_out, _ = smoke_run
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "satp.cli", "run", str(SMOKE), "--out", str(out), "--until", "cache", "--quiet"]
    # same intra-op thread count as this process (float reductions depend on it)
    env = {**os.environ, "OMP_NUM_THREADS": str(torch.get_num_threads())}
    proc = subprocess.Popen(cmd, env=env)
    last = out / "run" / "predictor" / "last.pt"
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

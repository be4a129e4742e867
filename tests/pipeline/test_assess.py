"""``satp assess``: a trained smoke run on recordings it has never seen, nothing retrained (issue 17, part 1).

The session's smoke run (pipeline/smoke.toml, every method trained; a module copy) is the trained run; it is
assessed on a synthetic INTERACTION-format intersection of another seed, geometry and map
offset, on recordings that do not fit it (too short, 1 Hz, kilometres), on files without
agent_type, and on the real INTERACTION sample in ../shared/data when it is there.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from satp.pipeline.assess import STEP_NAMES, assess
from satp.io import file_hash, tree_hash
from satp.data.synth import synth_interaction

SCENARIO = "SYN_Assess_Skewed"
REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "interaction"


def _hashes(root: Path, subs=("data", "run", "report", "manifests")) -> dict[str, str]:
    return {str(p.relative_to(root)): file_hash(p) for s in subs for p in sorted((root / s).rglob("*")) if p.is_file()}


def write_tracks(folder: Path, seconds: float = 30.0, hz: float = 10.0, scale: float = 1.0, agents: int = 6) -> Path:
    """An INTERACTION-layout scenario of cars on straight lines, sampled every 1/hz s of a 10 Hz clock (m, s)."""
    d = folder / "recorded_trackfiles" / "SYN_Misfit"
    d.mkdir(parents=True, exist_ok=True)
    frames = np.arange(1, int(round(seconds * 10)) + 1, int(round(10 / hz)))
    rows = []
    for i in range(agents):
        v = 5.0 + i
        t = frames / 10.0
        rows.append(pl.DataFrame({
            "track_id": i + 1, "frame_id": frames, "timestamp_ms": frames * 100, "agent_type": "car",
            "x": scale * (1000.0 + v * t), "y": scale * (990.0 + 4.0 * i), "vx": scale * v, "vy": 0.0,
            "psi_rad": 0.0, "length": 4.5, "width": 1.8}))
    pl.concat(rows).write_csv(d / "vehicle_tracks_000.csv")
    return folder


@pytest.fixture(scope="module")
def trained(smoke_copy) -> Path:
    """A copy of the session's smoke run (tests/conftest.py; every training stage), rather than a second run."""
    return smoke_copy[0]


@pytest.fixture(scope="module")
def new_raw(tmp_path_factory) -> Path:
    raw = tmp_path_factory.mktemp("assess_raw")
    synth_interaction(raw, scenario=SCENARIO, minutes=1.0, seed=11, arm_deg=(25.0, 110.0, 205.0, 300.0),
                      half_width=9.5, origin=(2500.0, 1500.0))
    return raw


@pytest.fixture(scope="module")
def assessed(trained, new_raw, tmp_path_factory):
    before = tree_hash(trained / "run")
    out = tmp_path_factory.mktemp("assess_out") / "out"
    res = assess(trained, new_raw, "interaction", out, quiet=True)
    return out, res, before


def test_every_trained_method_ran_and_the_trained_run_is_untouched(assessed, trained):
    out, res, before = assessed
    assert set(res["status"].values()) == {"ran"}
    assert tree_hash(trained / "run") == before
    diag = {p.stem for p in (out / "run" / "diagnostics").glob("*.parquet")}
    assert diag == {p.stem for p in (trained / "run" / "diagnostics").glob("*.parquet")}  # every trained method
    assert {"sa__concat-lstm-distance", "sa__concat-lstm-distance-joint", "mu_nmap__default",
            "mu_entropy__default", "mc_dropout__default", "ensemble__default", "ae__default"} <= diag
    pred = {p.stem for p in (out / "run" / "predictions").glob("*.parquet")}
    assert pred == {"predictor__default", "cv__default", "joint__default", "mu__default", "mc_dropout__default",
                    "ensemble__default"}
    m = pl.read_parquet(out / "run" / "metrics.parquet")
    assert set(m["dataset"]) == {"interaction"}
    assert {"I", "IV", "V", "VI"} <= set(m["paper_table"])
    trained_m = pl.read_parquet(trained / "run" / "metrics.parquet")
    assert set(m.filter(pl.col("paper_table") == "I")["method"]) == set(
        trained_m.filter(pl.col("paper_table") == "I")["method"]) >= {
        "sa", "mu_nmap", "mu_entropy", "mc_dropout", "ensemble", "ae"}
    assert m.filter((pl.col("paper_table") == "V")).height == 6  # one row per future step


def test_report_and_views_exist(assessed):
    from satp.query import connect, query, views

    out, res, _ = assessed
    html = (out / "report" / "index.html").read_text()
    assert f"<title>{SCENARIO} (INTERACTION)" in html and f"<h1>{SCENARIO} (INTERACTION)" in html
    assert res["name"] == SCENARIO
    con = connect(out)
    try:
        assert {"tracks", "tracks_2hz", "windows", "samples", "predictions", "diagnostics", "metrics"} <= set(views(con))
    finally:
        con.close()
    txt = query(out, "SELECT count(*) AS n FROM predictions p JOIN diagnostics d ON d.pred_method = p.method "
                     "AND d.pred_variant = p.variant AND d.sample_id = p.sample_id AND d.slot = p.slot "
                     "AND d.step = p.step WHERE d.method = 'sa'", "json")
    assert json.loads(txt)[0]["n"] > 0


def test_predictions_are_the_new_data_all_test(assessed):
    out, _, _ = assessed
    for kind in ("predictions", "diagnostics"):
        df = pl.concat([pl.read_parquet(p).select("dataset", "record", "split")
                        for p in (out / "run" / kind).glob("*.parquet")])
        assert set(df["record"]) == {f"{SCENARIO}_000"}
        assert set(df["dataset"]) == {"interaction"} and set(df["split"]) == {"test"}
    samples = pl.read_parquet(out / "data" / "windows" / "samples.parquet")
    assert set(samples["split"]) == {"test"} and samples.height > 0


def test_windows_use_the_runs_settings(assessed, trained):
    out, res, _ = assessed
    new = json.loads((out / "data" / "windows" / "meta.json").read_text())
    old = json.loads((trained / "data" / "windows" / "meta.json").read_text())
    for k in ("history", "future", "stride", "max_agents", "neighbor_radius", "max_hop", "target_policy", "hz"):
        assert new[k] == old[k], k
    rj = json.loads((out / "run" / "run.json").read_text())
    assert (out / "run" / rj["data_dir"]).resolve() == (out / "data").resolve()
    a = rj["assessment"]
    assert (out / "run" / a["trained_run"]).resolve() == (trained / "run").resolve()
    assert a["checkpoints"]["predictor"] == file_hash(trained / "run" / "predictor" / "best.pt")
    assert a["checkpoints"]["sa/concat-lstm-distance"] == file_hash(
        trained / "run" / "sa" / "concat-lstm-distance" / "best.pt")
    assert {"ensemble/predictor", "ensemble/member_1", "mu", "ae", "mc_dropout", "joint"} <= set(a["checkpoints"])


def test_predictor_and_sa_equal_running_them_directly(assessed, trained, tmp_path):
    from satp.stages.cache import cache_predictor
    from satp.contracts.cache_store import CacheStore
    from satp.engine.frozen import load_predictor
    from satp.stages.sa import estimate
    from satp.engine.frozen import load_sa

    out, _, _ = assessed
    from satp.engine.runners import frozen_predictor

    adapter, _ = load_predictor(trained / "run", "cpu")  # frozen inference: through its plan, as the cache stage
    cache_predictor(frozen_predictor(adapter), out / "data" / "windows", tmp_path / "cache", tmp_path, quiet=True)
    mine = pl.read_parquet(out / "run" / "predictions" / "predictor__default.parquet")
    direct = pl.read_parquet(tmp_path / "predictions" / "predictor__default.parquet")
    assert mine.equals(direct)
    est = estimate(load_sa(trained / "run", "concat-lstm-distance", "cpu"), CacheStore(tmp_path / "cache"))
    diag = pl.read_parquet(out / "run" / "diagnostics" / "sa__concat-lstm-distance.parquet").sort(
        "sample_id", "slot", "step")
    np.testing.assert_allclose(diag["est"].to_numpy().reshape(est.shape), est, rtol=1e-6, atol=1e-6)


@pytest.fixture(scope="module")
def short_untyped(trained, new_raw, tmp_path_factory):
    """The first 20 s (of 60) of ``new_raw`` without its agent_type column, assessed -> (raw, out, result): for
    the files-without-agent_type test and the stride override (a third of new_raw's windows: a third of the
    models' work; ingest accepts files without agent_type, as unknown)."""
    raw = tmp_path_factory.mktemp("short_raw")
    dst = raw / "recorded_trackfiles" / SCENARIO
    dst.mkdir(parents=True)
    for f in (new_raw / "recorded_trackfiles" / SCENARIO).glob("*.csv"):
        df = pl.read_csv(f)
        df.filter(pl.col("timestamp_ms") <= df["timestamp_ms"].min() + 20_000).drop("agent_type").write_csv(dst / f.name)
    out = tmp_path_factory.mktemp("short_out") / "out"
    return raw, out, assess(trained, raw, "interaction", out, quiet=True)


def test_second_assess_recomputes_nothing(assessed, trained, new_raw):
    out, _, _ = assessed
    before = _hashes(out)
    res = assess(trained, new_raw, "interaction", out, quiet=True)
    assert set(res["status"].values()) == {"skipped"}
    assert _hashes(out) == before
    summary = json.loads((out / "assess.json").read_text())
    assert set(summary["status"].values()) == {"skipped"}
    assert "[predictor] up to date, skipped" in (out / "assess.log").read_text()


def test_stride_override_and_refused_settings(trained, new_raw, short_untyped, tmp_path):
    raw, out3, _ = short_untyped
    for item, what in (("windows.history=8", "refused"), ("windows.max_agents=60", "refused"),
                       ("resample.hz=10", "refused"), ("windows.neighbor_radius=10", "refused"),
                       ("windows.colour=3", "unknown setting"), ("windows.stride=0", "positive")):
        with pytest.raises(ValueError, match=what):
            assess(trained, new_raw, "interaction", tmp_path / "x", overrides=[item], quiet=True)
    assert not (tmp_path / "x" / "data").exists()  # refused before anything is written
    s1 = tmp_path / "s1"
    shutil.copytree(out3, s1, symlinks=True)  # a finished assess at the run's stride (3), not a second one
    res = assess(trained, raw, "interaction", s1, overrides=["windows.stride=1", "windows.history=6"], quiet=True)
    assert {k for k, v in res["status"].items() if v == "skipped"} == {"ingest", "resample"}  # the stride reruns
    assert {k for k, v in res["status"].items() if v == "ran"} == set(STEP_NAMES) - {"ingest", "resample"}
    n1 = pl.read_parquet(s1 / "data" / "windows" / "samples.parquet").height
    n3 = pl.read_parquet(out3 / "data" / "windows" / "samples.parquet").height
    assert res["settings"]["windows"]["stride"] == 1 and n1 > 2 * n3
    assert file_hash(s1 / "report" / "index.html") != file_hash(out3 / "report" / "index.html")  # a new report
    pred = pl.read_parquet(s1 / "run" / "predictions" / "predictor__default.parquet")
    assert pred["sample_id"].n_unique() == n1  # every stride-1 window predicted, none of the stride-3 ones left


def test_a_failed_assess_leaves_no_results_of_the_previous_recording(trained, assessed, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(assessed[0], out, symlinks=True)  # a finished assess of new_raw (the module's), not a second one
    assert list((out / "run").rglob("*.parquet")) and (out / "report" / "index.html").exists()
    with pytest.raises(ValueError, match="long enough"):
        assess(trained, write_tracks(tmp_path / "short", seconds=4.0), "interaction", out, quiet=True)
    assert not list((out / "run").rglob("*.parquet")) and not (out / "report" / "index.html").exists()
    assert sorted(p.stem for p in (out / "manifests").glob("*.json")) == ["ingest", "resample"]
    summary = json.loads((out / "assess.json").read_text())
    assert summary["status"]["windows"] == "failed"


@pytest.mark.parametrize("seconds, hz, scale, message", [
    (4.0, 10.0, 1.0, "no agent is observed long enough for one window"),
    (30.0, 1.0, 1.0, "recorded at 1 Hz .* cannot be resampled to the run's 2 Hz grid"),
    (30.0, 10.0, 0.001, "coordinates do not look like the run's metres"),
])
def test_a_recording_that_does_not_fit_gets_one_clear_line(trained, tmp_path, seconds, hz, scale, message):
    raw = write_tracks(tmp_path / "raw", seconds, hz, scale)
    with pytest.raises(ValueError, match=message) as e:
        assess(trained, raw, "interaction", tmp_path / "out", quiet=True)
    assert "\n" not in str(e.value)


def test_cli_turns_a_misfit_into_error_and_exit_2(trained, tmp_path):
    from typer.testing import CliRunner

    from satp.cli import app

    runner = CliRunner()
    assert "Example:" in runner.invoke(app, ["assess", "--help"]).output
    raw = write_tracks(tmp_path / "raw", seconds=4.0)
    r = runner.invoke(app, ["assess", str(trained), str(raw), "--dataset", "interaction", "--out",
                            str(tmp_path / "out"), "--quiet"])
    assert r.exit_code == 2
    assert "error:" in r.output and "long enough for one window" in r.output


def test_files_without_agent_type_are_assessed_as_unknown(short_untyped):
    _, out, res = short_untyped
    pred = pl.read_parquet(out / "run" / "predictions" / "predictor__default.parquet")
    assert set(pred["agent_type"]) == {"unknown"} and set(pred["agent_group"]) == {"unknown"}
    assert any("agent_type" in n for n in res["notes"])
    assert (out / "report" / "index.html").exists()


@pytest.mark.skipif(not (REAL / "recorded_trackfiles" / "DR_DEU_Roundabout_OF").is_dir(),
                    reason="the real INTERACTION sample (../shared/data/interaction) is not on this machine")
def test_real_interaction_sample(trained, tmp_path):
    """Every method of the smoke run on the real recording at every other window start of the run's (stride 6,
    not 3: half the windows; tests/test_real_gl.py assesses it with a GL-trained run at that run's stride, 8)."""
    before = tree_hash(REAL)
    res = assess(trained, REAL, "interaction", tmp_path / "out", overrides=["windows.stride=6"], quiet=True)
    assert tree_hash(REAL) == before  # read only
    assert res["settings"]["windows"]["stride"] == 6
    assert res["name"] == "DR_DEU_Roundabout_OF"
    assert "DR_DEU_Roundabout_OF (INTERACTION)" in (tmp_path / "out" / "report" / "index.html").read_text()
    pred = pl.read_parquet(tmp_path / "out" / "run" / "predictions" / "predictor__default.parquet")
    assert set(pred["record"]) == {"DR_DEU_Roundabout_OF_000"} and pred.height > 0
    m = pl.read_parquet(tmp_path / "out" / "run" / "metrics.parquet")
    assert m.filter((pl.col("paper_table") == "I") & (pl.col("method") == "sa"))["sas"].is_not_null().all()


def test_inference_entry_points_reproduce_the_runs_own_tables(trained, tmp_path):
    """build_cache_for, load_joint_adapter and diagnose_cache on the run's own data give the run's own tables."""
    from satp.stages.cache import build_cache_for, cache_predictor
    from satp.stages.sa import diagnose_cache
    from satp.engine.frozen import load_joint_adapter

    run, data = trained / "run", trained / "data"
    build_cache_for(run, data, tmp_path, "cpu", quiet=True)
    adapter, meta = load_joint_adapter(run, "cpu")
    cache_predictor(adapter, data / "windows", tmp_path / "joint" / "cache", tmp_path, "joint", quiet=True)
    diagnose_cache(run, "concat-lstm-distance", tmp_path / "cache", tmp_path, "cpu")
    diagnose_cache(run, meta["variant"], tmp_path / "joint" / "cache", tmp_path, "cpu")
    for t in ("predictions/predictor__default", "predictions/cv__default", "predictions/joint__default",
              "diagnostics/sa__concat-lstm-distance", f"diagnostics/sa__{meta['variant']}"):
        assert pl.read_parquet(tmp_path / f"{t}.parquet").equals(pl.read_parquet(run / f"{t}.parquet")), t


def test_the_fitted_floor_uses_the_runs_kept_models_and_refitting_gives_the_same(assessed, trained, tmp_path):
    """The trained run's floors stage kept its fitted regressors (RUN_DIR/floors.models.pkl); assess read them. A
    copy of the run whose kept file or record does not match fits them again: the same estimates, exactly."""
    from satp.contracts.cache_store import CacheStore
    from satp.contracts.window_store import WindowStore
    from satp.stages import floors as F

    out, res, _ = assessed
    assert res["results"]["floors"]["models"] == {"floor_fitted": "kept"}
    kept = F.trained_models(trained / "run", ["floor_fitted"], 0)["floor_fitted"]
    store, win = CacheStore(out / "run" / "cache"), WindowStore(out / "data" / "windows")
    X = F.floor_matrix("floor_fitted", store, win)
    est = F.predict_floor(kept, X)
    diag = pl.read_parquet(out / "run" / "diagnostics" / "floor_fitted__default.parquet").sort("sample_id", "slot", "step")
    order = store.index.sort("sample_id", "slot")["row"].to_numpy()
    np.testing.assert_array_equal(diag["est"].to_numpy().reshape(len(order), -1), est[order])
    # a copy of the run's floors (cache, manifest, kept file; its data linked): kept while everything matches
    run = tmp_path / "root" / "run"
    shutil.copytree(trained / "run" / "cache", run / "cache")
    for f in ("run.json", "floors.manifest.json", F.MODELS_FILE):
        shutil.copy(trained / "run" / f, run / f)
    (tmp_path / "root" / "data").symlink_to((trained / "data").resolve())
    assert F.run_models(run, ["floor_fitted"], 0)[1] == {"floor_fitted": "kept"}
    assert F.trained_models(run, ["floor_fitted"], 1) == {}  # another seed
    man = json.loads((run / "floors.manifest.json").read_text())
    man["models"]["inputs"]["cache_err"] = "0" * 64  # fitted on another cache
    (run / "floors.manifest.json").write_text(json.dumps(man))
    assert F.trained_models(run, ["floor_fitted"], 0) == {}
    shutil.copy(trained / "run" / "floors.manifest.json", run / "floors.manifest.json")
    with open(run / F.MODELS_FILE, "ab") as f:
        f.write(b"\0")  # not the file the manifest describes
    models, how = F.run_models(run, ["floor_fitted"], 0)
    assert how == {"floor_fitted": "fitted again"}
    np.testing.assert_array_equal(F.predict_floor(models["floor_fitted"], X), est)

"""Bring your own predictor (issue 32): export targets, import predictions, validation, the Predictor protocol.

On the tiny cached run of tests/conftest.py (18 windows, 66 target agents); the whole path through
calibrate and report on the smoke run is tests/pipeline/test_byo_smoke.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch
from typer.testing import CliRunner

from satp.cli import app
from satp.contracts import schemas
from satp.contracts.cache_store import CacheStore
from satp.contracts.layout import RunLayout
from satp.contracts.window_store import WindowStore
from satp.data.targets import target_table
from satp.io import tree_hash
from satp.models.base import PredictorOutput, as_predictor_output
from satp.stages.imported import cache_python_predictor, import_predictions

T = 6
KEY = ["dataset", "record", "track_id", "t0_ms", "step"]


def cv_outside(targets: pl.DataFrame) -> pl.DataFrame:
    """Constant velocity computed from the exported targets only (world frame, no satp code)."""
    return (targets.with_columns(vx=pl.col("hist_x_6") - pl.col("hist_x_5"), vy=pl.col("hist_y_6") - pl.col("hist_y_5"))
            .with_columns(step=pl.lit(list(range(1, T + 1)))).explode("step")
            .select("dataset", "record", "track_id", "t0_ms", "step",
                    pred_x=pl.col("hist_x_6") + pl.col("step") * pl.col("vx").fill_null(0.0),
                    pred_y=pl.col("hist_y_6") + pl.col("step") * pl.col("vy").fill_null(0.0)))


@pytest.fixture(scope="module")
def run(tiny_cached_run) -> Path:
    return tiny_cached_run / "run"


@pytest.fixture(scope="module")
def targets(tiny_cached_run) -> pl.DataFrame:
    return target_table(tiny_cached_run / "data")


@pytest.fixture(scope="module")
def cv_file(targets, tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("byo") / "cv.parquet"
    cv_outside(targets).write_parquet(p)
    return p


def _split_ade_fde(path: Path) -> dict:
    df = pl.read_parquet(path).filter(pl.col("step") == 1)
    return {r[0]: (r[1], r[2], r[3]) for r in df.group_by("split").agg(pl.col("ade").mean(), pl.col("fde").mean(),
                                                                         pl.len()).iter_rows()}


# -- export ------------------------------------------------------------------------------
def test_targets_are_every_target_agent_with_its_world_history_and_no_truth(tiny_cached_run, targets):
    store = WindowStore(tiny_cached_run / "data" / "windows")
    target = np.asarray(store.array("target"))
    assert targets.height == int(target.sum()) == 66
    assert targets.columns == schemas.load("targets").names
    assert not [c for c in targets.columns if c.startswith(("fut", "gt", "err", "ade", "fde"))]
    assert targets.select(pl.struct("dataset", "record", "track_id", "t0_ms").is_duplicated().sum()).item() == 0
    s, v = np.nonzero(target)
    assert targets["sample_id"].to_list() == s.tolist() and targets["slot"].to_list() == v.tolist()
    hist, origin = np.asarray(store.array("hist_xy")), np.asarray(store.array("origin"))
    for k in (1, 6):
        assert np.array_equal(targets[f"hist_x_{k}"].to_numpy(), hist[s, 0, k - 1, v] + origin[s, 0])
        assert np.array_equal(targets[f"hist_y_{k}"].to_numpy(), hist[s, 1, k - 1, v] + origin[s, 1])
    t0 = store.samples.select("sample_id", "t0").to_dict(as_series=False)
    t0_of = dict(zip(t0["sample_id"], t0["t0"]))
    assert targets["t0_ms"].to_list() == [round(t0_of[i] * 1000) for i in s.tolist()]
    assert set(targets["n_future"]) == {6} and set(targets["dt"]) == {0.5}
    # cache order: the rows of the built-in predictor's cache
    idx = CacheStore(tiny_cached_run / "run" / "cache").index.sort("row")
    assert idx["track_id"].to_list() == targets["track_id"].to_list()


def test_export_targets_cli_writes_parquet_and_csv(tiny_cached_run, tmp_path, targets):
    for name in ("t.parquet", "t.csv"):
        res = CliRunner().invoke(app, ["export-targets", str(tiny_cached_run / "run"), "--out", str(tmp_path / name)])
        assert res.exit_code == 0, res.output
        assert "66 target agents" in res.output
    assert pl.read_parquet(tmp_path / "t.parquet").equals(targets)
    csv = pl.read_csv(tmp_path / "t.csv")
    assert csv.height == 66 and csv["t0_ms"].to_list() == targets["t0_ms"].to_list()


# -- import ------------------------------------------------------------------------------
def test_imported_constant_velocity_gives_the_builtin_cv_rows_ade_fde(run, cv_file):
    res = import_predictions(run, cv_file, "cv_outside", quiet=True)
    sub = RunLayout(run).imported("cv_outside")
    got = _split_ade_fde(RunLayout(sub).table("predictions", "predictor"))
    ref = _split_ade_fde(RunLayout(run).table("predictions", "cv"))
    assert got.keys() == ref.keys() == {"train", "val", "test"}
    for s in ref:
        # the built-in CV extrapolates the float32 displacement channel, the outside one float64 positions:
        # equal to float32 rounding of a displacement (measured 1.3e-8 m on ADE)
        assert got[s][2] == ref[s][2]
        assert got[s][0] == pytest.approx(ref[s][0], abs=1e-6) and got[s][1] == pytest.approx(ref[s][1], abs=1e-6)
        assert round(got[s][0], 3) == round(ref[s][0], 3) and round(got[s][1], 3) == round(ref[s][1], 3)
    assert res["metrics"]["test"]["n_agents"] == ref["test"][2]
    # the imported predictor's cache is a stage-1 cache like the built-in one: same rows, truth and history
    a, b = CacheStore(RunLayout(run).cache), CacheStore(RunLayout(sub).cache)
    assert a.index.drop("row").equals(b.index.drop("row"))
    for k in ("gt", "hist"):
        assert np.array_equal(np.asarray(a.array(k)), np.asarray(b.array(k)))
    assert b.array("graph_features").shape == (66, 6, 1) and not np.asarray(b.array("graph_features")).any()
    assert b.meta["method"] == "predictor" and b.meta["predictor_name"] == "cv_outside"


def test_a_python_predictor_through_the_protocol_equals_the_builtin_cv_exactly(run):
    cache_python_predictor(run, "satp.models.cv:ConstantVelocity", "cv_python", quiet=True)
    got = pl.read_parquet(RunLayout(RunLayout(run).imported("cv_python")).table("predictions", "predictor"))
    ref = pl.read_parquet(RunLayout(run).table("predictions", "cv"))
    assert got.drop("method").equals(ref.drop("method"))


def test_csv_and_feature_columns(run, cv_file, tmp_path, targets):
    df = pl.read_parquet(cv_file)
    emb = targets.select("dataset", "record", "track_id", "t0_ms",
                         emb_0=pl.col("hist_x_6") * 0.01, emb_1=pl.int_range(pl.len()).cast(pl.Float64))
    p = tmp_path / "feat.csv"
    df.join(emb, on=["dataset", "record", "track_id", "t0_ms"]).write_csv(p)
    res = import_predictions(run, p, "cv_feat", quiet=True)
    assert res["features"] == ["emb_0", "emb_1"]
    store = CacheStore(RunLayout(RunLayout(run).imported("cv_feat")).cache)
    gf = np.asarray(store.array("graph_features"))
    assert gf.shape == (66, 6, 2)
    assert np.array_equal(gf[:, 3, 1], np.arange(66, dtype=np.float32))  # repeated over the history steps
    assert np.array_equal(gf[:, 0], gf[:, 5])
    base = pl.read_parquet(RunLayout(RunLayout(run).imported("cv_outside")).table("predictions", "predictor"))
    got = pl.read_parquet(RunLayout(RunLayout(run).imported("cv_feat")).table("predictions", "predictor"))
    assert np.abs(got["pred_x"].to_numpy() - base["pred_x"].to_numpy()).max() < 1e-9  # CSV text round trip


def _bad_files(cv: pl.DataFrame) -> dict[str, tuple[pl.DataFrame, str]]:
    nan = cv.with_columns(pl.when(pl.int_range(pl.len()) == 7).then(float("nan")).otherwise(pl.col("pred_x"))
                          .alias("pred_x"))
    inf = cv.with_columns(pl.when(pl.int_range(pl.len()) == 3).then(float("inf")).otherwise(pl.col("pred_y"))
                          .alias("pred_y"))
    return {
        "missing": (cv.filter(~((pl.int_range(pl.len()) >= 12) & (pl.int_range(pl.len()) < 18))),
                    "6 target key(s) missing (1 agents"),
        "nan": (nan, "rows [7]: column 'pred_x': 1 value(s) that are not finite"),
        "inf": (inf, "rows [3]: column 'pred_y': 1 value(s) that are not finite"),
        "step7": (cv.with_columns(pl.when(pl.int_range(pl.len()) == 5).then(7).otherwise(pl.col("step"))
                                  .alias("step")), "rows [5]: column 'step': 1 value(s) outside 1..6"),
        "step0": (pl.concat([cv, cv.head(2).with_columns(step=pl.lit(0, dtype=pl.Int64))]),
                  "column 'step': 2 value(s) outside 1..6"),
        "duplicate": (pl.concat([cv, cv.slice(10, 3)]), "3 duplicate key(s)"),
        "extra": (pl.concat([cv, cv.head(6).with_columns(track_id=pl.lit("no-such-track"))]),
                  "6 key(s) match no target window, first: dataset="),
        "no_column": (cv.drop("t0_ms"), "missing column(s) ['t0_ms']"),
        "text_feature": (cv.with_columns(note=pl.lit("x")), "column 'note' (String) is not numeric"),
        "varying_feature": (cv.with_columns(f=pl.col("step").cast(pl.Float64)),
                            "column 'f': differs between the steps of 66 target(s)"),
        "float_t0": (cv.with_columns(pl.col("t0_ms") + 0.5), "column 't0_ms' (Float64): expected integers"),
    }


@pytest.mark.parametrize("case", ["missing", "nan", "inf", "step7", "step0", "duplicate", "extra", "no_column",
                                  "text_feature", "varying_feature", "float_t0"])
def test_a_bad_file_is_one_line_exit_2_and_leaves_the_run_as_it_was(run, cv_file, tmp_path, case):
    df, want = _bad_files(pl.read_parquet(cv_file))[case]
    p = tmp_path / f"{case}.parquet"
    df.write_parquet(p)
    before = tree_hash(run)
    res = CliRunner().invoke(app, ["import-predictions", str(run), str(p), "--name", f"bad_{case}", "--no-assess"])
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {p}: "), res.output
    assert want in lines[0], lines[0]
    assert tree_hash(run) == before
    assert not RunLayout(run).imported(f"bad_{case}").exists()
    assert not [q for q in RunLayout(run).predictors_root.iterdir() if q.name.startswith(".")]


def test_missing_keys_name_the_first_keys_and_the_count(run, cv_file, tmp_path):
    cv = pl.read_parquet(cv_file)
    first = cv.row(12, named=True)
    p = tmp_path / "m.parquet"
    cv.filter(pl.int_range(pl.len()) != 12).write_parquet(p)
    with pytest.raises(ValueError) as e:
        import_predictions(run, p, "m", quiet=True)
    msg = str(e.value)
    assert "1 target key(s) missing" in msg
    assert (f"dataset={first['dataset']!r}, record={first['record']!r}, track_id={first['track_id']!r}, "
            f"t0_ms={first['t0_ms']}, step={first['step']}") in msg


def test_an_existing_name_needs_force_and_is_replaced_whole(run, cv_file, tmp_path):
    with pytest.raises(ValueError, match="exists already; give --force"):
        import_predictions(run, cv_file, "cv_outside", quiet=True)
    ca = pl.read_parquet(cv_file).with_columns(pl.col("pred_x") + 1.0)
    p = tmp_path / "shifted.parquet"
    ca.write_parquet(p)
    import_predictions(run, p, "shifted", quiet=True)
    sub = RunLayout(run).imported("shifted")
    (sub / "stale_file").write_text("from the old import")
    import_predictions(run, cv_file, "shifted", force=True, quiet=True)
    assert not (sub / "stale_file").exists()
    assert _split_ade_fde(RunLayout(sub).table("predictions", "predictor")) == \
        _split_ade_fde(RunLayout(RunLayout(run).imported("cv_outside")).table("predictions", "predictor"))


def test_bad_names_and_bad_python_predictors_are_user_errors(run):
    for name in ("predictor", "cv", ".hidden", "a/b", ""):
        with pytest.raises(ValueError, match="predictor name"):
            import_predictions(run, "x.parquet", name)
    with pytest.raises(ValueError, match="expected 'module:Class'"):
        cache_python_predictor(run, "satp.models.cv.ConstantVelocity", "p")
    with pytest.raises(ValueError, match="cannot load it"):
        cache_python_predictor(run, "satp.models.cv:Nope", "p")
    with pytest.raises(ValueError, match="cannot build it"):
        cache_python_predictor(run, "satp.models.cv:ConstantVelocity", "p", {"horizon": 3})
    assert not RunLayout(run).imported("p").exists()


# -- the protocol ------------------------------------------------------------------------
def _batch(B=2, V=3):
    target = torch.tensor([[True, False, True], [False, True, False]])
    return {"target": target, "present": torch.ones(B, V, dtype=torch.bool)}


def test_protocol_outputs_are_packed_and_checked():
    b = _batch()
    pred = torch.arange(3 * 6 * 2, dtype=torch.float64).reshape(3, 6, 2)
    out = as_predictor_output(pred, b, "target", 6, 6)
    assert out.idx.tolist() == [0, 2, 4] and out.feature.shape == (3, 6, 1) and torch.equal(out.pred_rel, pred)
    out = as_predictor_output((pred, torch.ones(3, 5)), b, "target", 6, 6)
    assert out.feature.shape == (3, 6, 5)
    same = PredictorOutput(pred, torch.zeros(3, 6, 4), torch.tensor([0, 2, 4]))
    assert as_predictor_output(same, b, "target", 6, 6).feature.shape == (3, 6, 4)
    with pytest.raises(ValueError, match=r"shape \(2, 6, 2\); expected \(3, 6, 2\)"):
        as_predictor_output(pred[:2], b, "target", 6, 6)
    with pytest.raises(ValueError, match="NaN or inf"):
        as_predictor_output(pred * float("nan"), b, "target", 6, 6)
    with pytest.raises(ValueError, match="features of shape"):
        as_predictor_output((pred, torch.ones(2, 5)), b, "target", 6, 6)
    with pytest.raises(ValueError, match="idx of 2 agents"):
        as_predictor_output(PredictorOutput(pred[:2], torch.zeros(2, 6, 1), torch.tensor([0, 2])), b, "target", 6, 6)


def test_predictor_summary_and_query_show_every_predictor(run):
    from satp.eval.predictors import predictor_summary
    from satp.query import query

    df = predictor_summary(run)
    names = df["predictor"].unique(maintain_order=True).to_list()
    assert names[:2] == ["predictor", "cv"] and {"cv_outside", "cv_python", "cv_feat", "shifted"} <= set(names)
    t = df.filter(pl.col("split") == "test")
    ade = dict(zip(t["predictor"], t["ade"]))
    assert ade["cv_python"] == ade["cv"]
    assert ade["cv_outside"] == pytest.approx(ade["cv"], abs=1e-6)
    out = query(run, "SELECT predictor, n_agents FROM predictor_summary WHERE split = 'test' ORDER BY predictor",
                "csv")
    assert "cv_outside,22" in out.splitlines()


def test_the_config_form_is_checked_before_any_stage(tmp_path):
    from satp.pipeline.runner import PIPELINE_DIR, ConfigError, load_config

    smoke = PIPELINE_DIR / "smoke.toml"
    assert load_config(smoke)["predictors"] == {"cv_python": {"source": "satp.models.cv:ConstantVelocity"}}
    cases = {
        'predictors.x.source="nope"': "[predictors.x]: source = 'nope'; allowed: \"file\" (with path) or \"module:Class\"",
        'predictors.x.source="file"': "[predictors.x]: source = \"file\" needs path",
        "predictors.cv_python.foo=1": "[predictors.cv_python]: unknown key(s) ['foo']",
        'predictors.cv.source="file"': "[predictors.cv]: predictor name 'cv'",
        'predictors.x.kwargs=3': "[predictors.x]: source = None",
    }
    for item, want in cases.items():
        with pytest.raises(ConfigError) as e:
            load_config(smoke, [item])
        assert want in str(e.value), (item, str(e.value))


def test_the_builtin_predictors_implement_the_protocol(run):
    from satp.engine.frozen import load_predictor
    from satp.engine.batches import gather_batch
    from satp.models.base import TrajectoryPredictor
    from satp.models.cv import ConstantVelocity
    from satp.contracts.paths import run_data_dir

    adapter, _ = load_predictor(run, "cpu")
    store = WindowStore(run_data_dir(run) / "windows")
    batch = gather_batch(store, np.arange(4))
    for p in (adapter, ConstantVelocity(6)):
        assert isinstance(p, TrajectoryPredictor)
        out = as_predictor_output(p.predict(batch), batch, "target", 6, 6)
        assert out.pred_rel.shape == (int(batch["target"].sum()), 6, 2)

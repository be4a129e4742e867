"""Tests of satp.eval.evaluate on a tiny fake run folder with known errors and scores."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from satp.eval import metrics as M
from satp.cli import app
from satp.eval.evaluate import MANIFEST_NAME, _row_seed, evaluate, headline, load_joined, tables_for
from satp.io import file_hash, read_parquet_metadata
from satp.contracts.schemas import load as load_schema

T_F = 6
GROUPS = ["small_vehicle", "big_vehicle", "pedestrian", "two_wheeler"]
TYPES = {"small_vehicle": "car", "big_vehicle": "bus", "pedestrian": "pedestrian", "two_wheeler": "bicycle"}
# (dataset, split, n_samples); 3 agents (slots 0..2) per sample
LAYOUT = [("sind", "train", 3), ("sind", "test", 5), ("interaction", "test", 4)]


def _agents() -> pl.DataFrame:
    """One row per agent: sample_id, slot, dataset, split, agent_group, agent_type, idx."""
    rows, sid = [], 0
    for ds, split, n in LAYOUT:
        for _ in range(n):
            for slot in range(3):
                rows.append((sid, slot, ds, split))
            sid += 1
    df = pl.DataFrame(rows, schema=["sample_id", "slot", "dataset", "split"], orient="row")
    grp = [GROUPS[i % 4] for i in range(df.height)]
    return df.with_columns(pl.Series("agent_group", grp), pl.Series("agent_type", [TYPES[g] for g in grp]),
                           pl.Series("idx", np.arange(df.height)))


def _expand(agents: pl.DataFrame, values: np.ndarray, name: str) -> pl.DataFrame:
    """Per-step rows (agent x step) with a value column from an (A, T_F) array."""
    steps = pl.DataFrame({"step": np.arange(1, T_F + 1)})
    out = agents.join(steps, how="cross").sort(["idx", "step"])
    return out.with_columns(pl.Series(name, values.reshape(-1)))


def _write(df: pl.DataFrame, path: Path, schema: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    load_schema(schema).conform(df).write_parquet(path)


def _pred(agents, err, method, variant="default"):
    df = _expand(agents, err, "err")
    a = df.group_by("idx").agg(pl.col("err").mean().alias("ade"), pl.col("err").last().alias("fde"))
    return df.join(a, on="idx").with_columns(
        track_id=pl.col("slot").cast(pl.String), record=pl.lit("r0"), method=pl.lit(method),
        variant=pl.lit(variant), pred_x=pl.col("err"), pred_y=pl.lit(0.0), gt_x=pl.lit(0.0), gt_y=pl.lit(0.0))


def _diag(agents, est, method, variant, pred_method, pred_variant="default", fde_score=None):
    df = _expand(agents, est, "est")
    s = df.group_by("idx").agg(pl.col("est").mean().alias("score_ade"), pl.col("est").last().alias("score_fde"))
    df = df.join(s, on="idx")
    if fde_score is not None:
        df = df.with_columns(score_fde=pl.lit(fde_score))
    return df.with_columns(
        track_id=pl.col("slot").cast(pl.String), record=pl.lit("r0"), method=pl.lit(method),
        variant=pl.lit(variant), pred_method=pl.lit(pred_method), pred_variant=pl.lit(pred_variant))


@pytest.fixture(scope="module")
def fake():
    """Arrays of the fake run: agents frame and (A, T_F) errors / estimates."""
    rng = np.random.default_rng(0)
    ag = _agents()
    A = ag.height
    d = {
        "agents": ag,
        "err_pred": rng.gamma(2.0, 0.7, size=(A, T_F)).cumsum(1),
        "err_mu": rng.gamma(2.0, 0.8, size=(A, T_F)).cumsum(1),
        "err_joint": rng.gamma(2.0, 0.9, size=(A, T_F)).cumsum(1),
    }
    d["est_sa"] = d["err_pred"] + rng.normal(0, 1.0, size=(A, T_F))
    d["est_joint"] = d["err_joint"] + rng.normal(0, 1.0, size=(A, T_F))
    d["est_vel"] = d["err_pred"] + rng.normal(0, 3.0, size=(A, T_F))
    d["est_mu"] = rng.random((A, T_F))
    d["est_ae"] = np.round(d["err_pred"], 0)  # many ties
    return d


def _build(run: Path, d: dict) -> Path:
    ag = d["agents"]
    _write(_pred(ag, d["err_pred"], "predictor"), run / "predictions/predictor__default.parquet", "predictions")
    _write(_pred(ag, d["err_mu"], "mu"), run / "predictions/mu__default.parquet", "predictions")
    _write(_pred(ag, d["err_joint"], "joint"), run / "predictions/joint__default.parquet", "predictions")
    diags = [
        _diag(ag, d["est_sa"], "sa", "concat-lstm-distance", "predictor"),
        _diag(ag, d["err_pred"], "sa", "gf-none-distance", "predictor"),  # perfect: est = true error
        _diag(ag, d["est_vel"], "sa", "concat-lstm-velocity", "predictor"),
        _diag(ag, d["est_joint"], "sa", "concat-lstm-distance-joint", "joint"),
        _diag(ag, d["est_sa"], "sa", "concat-lstm-distance-src_val", "predictor"),
        _diag(ag, d["est_mu"], "mu_nmap", "default", "mu"),
        _diag(ag, d["est_ae"], "ae", "default", "predictor", fde_score=0.0),  # constant FDE score
    ]
    for df in diags:
        m, v = df["method"][0], df["variant"][0]
        _write(df, run / f"diagnostics/{m}__{v}.parquet", "diagnostics")
    return run


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, fake):
    return _build(tmp_path_factory.mktemp("run"), fake)


@pytest.fixture(scope="module")
def metrics(run_dir):
    return evaluate(run_dir, n_boot=50, seed=0)


def _test_mask(ag: pl.DataFrame, ds: str) -> np.ndarray:
    return ((ag["dataset"] == ds) & (ag["split"] == "test")).to_numpy()


def _row(m: pl.DataFrame, **kw) -> dict:
    f = m
    for k, v in kw.items():
        f = f.filter(pl.col(k) == v)
    assert f.height == 1, (kw, f)
    return f.row(0, named=True)


def test_row_counts_per_table(metrics):
    counts = dict(metrics.group_by("paper_table").len().iter_rows())
    # I: sa default, sa src_val, mu_nmap, ae | II: 2 | III: 2 | IV: 2  (x 2 kinds x 2 datasets)
    assert counts == {"I": 16, "II": 8, "III": 8, "IV": 8, "V": 12, "VI": 16}
    assert set(metrics.filter(pl.col("paper_table") == "II")["variant"]) == {"concat-lstm-distance", "gf-none-distance"}
    assert set(metrics.filter(pl.col("paper_table") == "III")["variant"]) == {"concat-lstm-distance", "concat-lstm-velocity"}
    assert set(metrics.filter(pl.col("paper_table") == "IV")["variant"]) == {"concat-lstm-distance",
                                                                     "concat-lstm-distance-joint"}
    assert set(metrics.filter(pl.col("paper_table") == "I")["variant"]) == {"concat-lstm-distance", "default",
                                                                    "concat-lstm-distance-src_val"}
    assert set(metrics["split"]) == {"test"}
    assert set(metrics["dataset"]) == {"sind", "interaction"}


def test_groups_and_kinds(metrics):
    vi = metrics.filter(pl.col("paper_table") == "VI")
    assert set(vi["agent_group"]) == set(GROUPS)
    assert set(vi["error_kind"]) == {"ade", "fde"}
    assert set(metrics.filter(pl.col("paper_table") != "VI")["agent_group"]) == {"all"}
    v = metrics.filter(pl.col("paper_table") == "V")
    assert sorted(set(v["error_kind"])) == [f"step{k}" for k in range(1, 7)]
    assert set(v["variant"]) == {"concat-lstm-distance"}
    assert set(metrics.filter(pl.col("paper_table").is_in(["I", "II", "III", "IV"]))["error_kind"]) == {"ade", "fde"}


def test_schema_sorted_and_deterministic(metrics):
    load_schema("metrics").validate(metrics)
    assert metrics.columns == load_schema("metrics").names
    keys = ["paper_table", "method", "variant", "dataset", "split", "error_kind", "agent_group"]
    assert metrics.equals(metrics.sort(keys))
    assert metrics.select(keys).is_unique().all()


@pytest.mark.parametrize("ds", ["sind", "interaction"])
def test_exact_sas_sa_default(metrics, fake, ds):
    mask = _test_mask(fake["agents"], ds)
    err, est = fake["err_pred"][mask], fake["est_sa"][mask]
    for kind, e, s in [("ade", err.mean(1), est.mean(1)), ("fde", err[:, -1], est[:, -1])]:
        r = _row(metrics, paper_table="I", variant="concat-lstm-distance", dataset=ds, error_kind=kind)
        assert r["n"] == mask.sum()
        assert r["sas"] == pytest.approx(M.sas(e, s), abs=1e-12)
        assert r["aucoc"] == pytest.approx(M.aucoc(e, s), abs=1e-12)
        assert r["aucoc_optimal"] == pytest.approx(M.aucoc_optimal(e), abs=1e-12)
        assert r["aucoc_random"] == pytest.approx(e.mean(), abs=1e-12)
        assert r["mean_error"] == pytest.approx(e.mean(), abs=1e-12)
        # agents are in (sample_id, slot) order, the seed depends only on the row key
        key = ("sa", "concat-lstm-distance", ds, kind, "all")
        lo, hi = M.sas_bootstrap(e, s, n_boot=50, seed=_row_seed(0, key))
        assert (r["sas_lo"], r["sas_hi"]) == pytest.approx((lo, hi), abs=1e-12)
        r2 = _row(metrics, paper_table="II", variant="concat-lstm-distance", dataset=ds, error_kind=kind)
        assert r2["sas"] == r["sas"]


def test_step_and_group_rows(metrics, fake):
    ag = fake["agents"]
    mask = _test_mask(ag, "sind")
    for k in range(1, 7):
        r = _row(metrics, paper_table="V", dataset="sind", error_kind=f"step{k}")
        e, s = fake["err_pred"][mask, k - 1], fake["est_sa"][mask, k - 1]
        assert r["sas"] == pytest.approx(M.sas(e, s), abs=1e-12)
        assert r["mean_error"] == pytest.approx(e.mean(), abs=1e-12)
    for g in GROUPS:
        gm = mask & (ag["agent_group"] == g).to_numpy()
        r = _row(metrics, paper_table="VI", dataset="sind", error_kind="ade", agent_group=g)
        e, s = fake["err_pred"][gm].mean(1), fake["est_sa"][gm].mean(1)
        assert r["n"] == gm.sum()
        assert r["sas"] == pytest.approx(M.sas(e, s), abs=1e-12)


def test_perfect_constant_and_own_trajectory(metrics, fake):
    for ds in ("sind", "interaction"):
        for kind in ("ade", "fde"):
            r = _row(metrics, paper_table="II", variant="gf-none-distance", dataset=ds, error_kind=kind)
            assert r["sas"] == 1.0
            assert r["aucoc"] == r["aucoc_optimal"]
        assert _row(metrics, method="ae", dataset=ds, error_kind="fde")["sas"] == pytest.approx(0.0, abs=1e-12)
    # joint and mu_nmap are scored against their own trajectories
    mask = _test_mask(fake["agents"], "interaction")
    r = _row(metrics, paper_table="IV", variant="concat-lstm-distance-joint", dataset="interaction", error_kind="fde")
    assert r["mean_error"] == pytest.approx(fake["err_joint"][mask, -1].mean(), abs=1e-12)
    assert r["sas"] == pytest.approx(M.sas(fake["err_joint"][mask, -1], fake["est_joint"][mask, -1]), abs=1e-12)
    r = _row(metrics, method="mu_nmap", dataset="interaction", error_kind="ade")
    assert r["mean_error"] == pytest.approx(fake["err_mu"][mask].mean(1).mean(), abs=1e-12)


def test_provenance_manifest_and_skip(run_dir, metrics):
    out = run_dir / "metrics.parquet"
    meta = read_parquet_metadata(out)
    assert meta["params"] == {"n_boot": 50, "seed": 0, "split": "test", "test_sets": "dataset"}
    assert meta["inputs"]["diagnostics/sa__concat-lstm-distance.parquet"] == file_hash(
        run_dir / "diagnostics/sa__concat-lstm-distance.parquet")
    assert len(meta["inputs"]) == 10
    man = (run_dir / MANIFEST_NAME).read_text()
    assert meta["manifest_key"] in man
    mtime = out.stat().st_mtime_ns
    assert evaluate(run_dir, n_boot=50, seed=0).equals(metrics)
    assert out.stat().st_mtime_ns == mtime  # skipped: manifest matched


def test_byte_identical_and_seed_changes_ci(run_dir, metrics, tmp_path):
    other = shutil.copytree(run_dir / "predictions", tmp_path / "r" / "predictions").parent
    shutil.copytree(run_dir / "diagnostics", other / "diagnostics")
    evaluate(other, n_boot=50, seed=0)
    assert file_hash(other / "metrics.parquet") == file_hash(run_dir / "metrics.parquet")
    m1 = evaluate(other, n_boot=50, seed=1)
    assert m1["sas"].equals(metrics["sas"])
    assert not m1["sas_lo"].equals(metrics["sas_lo"])
    m0 = evaluate(other, n_boot=0, seed=0)
    assert m0["sas_lo"].null_count() == m0.height


def test_missing_trajectory_is_a_clear_error(run_dir, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(run_dir / "diagnostics", bad / "diagnostics")
    (bad / "predictions").mkdir()
    shutil.copy(run_dir / "predictions/predictor__default.parquet", bad / "predictions")
    with pytest.raises(ValueError, match=r"no trajectory in predictions; first: method=mu_nmap variant=default "
                                         r"needs pred_method=mu"):
        load_joined(bad)
    with pytest.raises(FileNotFoundError, match="predictions: no parquet files"):
        evaluate(tmp_path / "empty")


def test_invalid_input_names_file_row_column(run_dir, tmp_path):
    bad = tmp_path / "bad2"
    shutil.copytree(run_dir, bad)
    f = bad / "diagnostics/ae__default.parquet"
    df = pl.read_parquet(f)
    df = df.with_columns(est=pl.when(pl.int_range(pl.len()) == 3).then(float("nan")).otherwise(pl.col("est")))
    df.write_parquet(f)
    with pytest.raises(ValueError, match=r"ae__default.parquet: rows \[3\]: column 'est'"):
        load_joined(bad)


def test_tables_for():
    assert tables_for("sa", "concat-lstm-distance") == ["I", "II", "III", "IV"]
    assert tables_for("sa", "add-conv-distance") == ["II"]
    assert tables_for("sa", "concat-lstm-position") == ["III"]
    assert tables_for("sa", "concat-lstm-distance-joint") == ["IV"]
    assert tables_for("sa", "concat-lstm-distance-joint-seed2") == ["IV"]  # one seed of [joint] seeds
    assert tables_for("sa", "concat-lstm-distance-src_kfold") == ["I"]
    assert tables_for("ensemble", "default") == ["I"]


def test_headline_and_cli(run_dir, metrics):
    text = headline(metrics)
    lines = text.splitlines()
    assert lines[0] == "SAS ADE / SAS FDE (test split)"
    assert lines[1].split() == ["method", "interaction", "sind"]
    assert lines[2].startswith("sa ")  # sa first
    sa = _row(metrics, paper_table="I", variant="concat-lstm-distance", dataset="sind", error_kind="ade")["sas"]
    assert f"{sa:5.3f}" in lines[2]
    assert any(ln.startswith("sa[concat-lstm-distance-src_val]") for ln in lines)
    assert len(lines) == 2 + 4
    res = CliRunner().invoke(app, ["evaluate", str(run_dir), "--n-boot", "50", "--seed", "0"])
    assert res.exit_code == 0, res.output
    assert text in res.output and "metrics.parquet (68 rows)" in res.output


def test_undefined_sas_is_null_with_warning(run_dir, tmp_path):
    # a Table VI group with one agent (sind test): all its errors are equal -> SAS undefined
    bad = tmp_path / "one"
    shutil.copytree(run_dir, bad)
    (bad / "metrics.parquet").unlink()
    for f in (bad / "diagnostics").glob("*.parquet"):
        df = pl.read_parquet(f)
        df = df.with_columns(agent_group=pl.when((pl.col("sample_id") == 4) & (pl.col("slot") == 0))
                             .then(pl.lit("unknown")).otherwise(pl.col("agent_group")))
        df.write_parquet(f)
    with pytest.warns(RuntimeWarning, match=r"2 metric row\(s\) have undefined SAS"):
        m = evaluate(bad, n_boot=10)
    u = m.filter(pl.col("agent_group") == "unknown")
    assert u.height == 2 and u["n"].to_list() == [1, 1] and u["sas"].null_count() == 2


def test_only_test_prediction_rows_join(tmp_path):
    """A non-test predictions row that shares its key (method, variant, sample_id, slot, step) with a test
    diagnostics row must not join (issue 34): only the test row's errors come back, exactly."""
    ag = pl.DataFrame({"sample_id": [0, 0], "slot": [0, 1], "dataset": ["sind", "sind"], "split": ["test", "test"],
                       "agent_group": ["small_vehicle"] * 2, "agent_type": ["car"] * 2, "idx": [0, 1]})
    err = np.arange(1.0, 1.0 + 2 * T_F).reshape(2, T_F)
    test_pred = _pred(ag, err, "predictor")
    # the same keys in the train split, other errors: a stale or mislabelled row of another split
    other = _pred(ag.with_columns(split=pl.lit("train")), err + 100.0, "predictor")
    run = tmp_path / "run"
    _write(pl.concat([other, test_pred]), run / "predictions/predictor__default.parquet", "predictions")
    _write(_diag(ag, err * 0.5, "sa", "concat-lstm-distance", "predictor"),
           run / "diagnostics/sa__concat-lstm-distance.parquet", "diagnostics")
    j = load_joined(run).sort(["sample_id", "slot", "step"])
    assert j.height == 2 * T_F
    assert j["err"].to_list() == err.reshape(-1).tolist()
    assert j["est"].to_list() == (err * 0.5).reshape(-1).tolist()
    assert j["fde"].to_list() == [err[0, -1]] * T_F + [err[1, -1]] * T_F

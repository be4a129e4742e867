"""Test sets (satp.eval.test_sets): one dataset, two locations, grouped per location, per dataset and by name.

A tiny run: dataset ``interaction`` with locations A (calib and test windows) and B (test windows only),
plus a SinD test set. Every number is checked against the metric functions on the rows of that set.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from satp.contracts.schemas import load as load_schema
from satp.eval import conformal as C
from satp.eval import metrics as M
from satp.eval import test_sets as TS
from satp.eval.calibrate import calibrate, summary
from satp.eval.evaluate import compute_metrics, evaluate, load_joined, trajectory_errors
from satp.pipeline.config import ConfigError, validate_config
from satp.query import connect

T_F = 4
# (sample_id, dataset, location, split); two agents (slots 0, 1) per window
WINDOWS = ([(i, "interaction", "A", "calib") for i in range(0, 12)]
           + [(i, "interaction", "A", "test") for i in range(12, 18)]
           + [(i, "interaction", "B", "test") for i in range(18, 26)]
           + [(i, "sind", "S", "test") for i in range(26, 30)])


def _agents() -> pl.DataFrame:
    rows = [(s, slot, ds, loc, sp) for s, ds, loc, sp in WINDOWS for slot in (0, 1)]
    df = pl.DataFrame(rows, schema=["sample_id", "slot", "dataset", "location", "split"], orient="row")
    return df.with_columns(pl.lit("small_vehicle").alias("agent_group"), pl.lit("car").alias("agent_type"),
                           pl.concat_str([pl.col("location"), pl.lit("_000")]).alias("record"),
                           pl.format("t{}", "slot").alias("track_id"), pl.int_range(pl.len()).alias("idx"))


def _per_step(ag: pl.DataFrame, values: np.ndarray, name: str) -> pl.DataFrame:
    steps = pl.DataFrame({"step": np.arange(1, T_F + 1, dtype=np.int64)})
    return ag.join(steps, how="cross").sort("idx", "step").with_columns(pl.Series(name, values.reshape(-1)))


@pytest.fixture(scope="module")
def arrays():
    rng = np.random.default_rng(7)
    ag = _agents()
    err = rng.gamma(2.0, 0.6, size=(ag.height, T_F)).cumsum(1)
    cv = err * 1.5 + 0.25
    return {"agents": ag, "err": err, "cv": cv,
            "est": err + rng.normal(0, 0.8, size=err.shape),  # sa
            "floor": rng.random(err.shape)}  # a floor that knows nothing


def _write(df: pl.DataFrame, path: Path, schema: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    load_schema(schema).conform(df).write_parquet(path)


def _build(root: Path, a: dict) -> Path:
    ag, run, data = a["agents"], root / "run", root / "data"
    (data / "windows").mkdir(parents=True)
    pl.DataFrame(WINDOWS, schema=["sample_id", "dataset", "location", "split"], orient="row").with_columns(
        pl.concat_str([pl.col("location"), pl.lit("_000")]).alias("record")).write_parquet(
        data / "windows" / "samples.parquet")
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"data_dir": "../data", "version": 2}))
    for method, err in (("predictor", a["err"]), ("cv", a["cv"])):
        df = _per_step(ag, err, "err")
        agg = df.group_by("idx").agg(pl.col("err").mean().alias("ade"), pl.col("err").last().alias("fde"))
        df = df.join(agg, on="idx").with_columns(method=pl.lit(method), variant=pl.lit("default"),
                                                  pred_x=pl.col("err"), pred_y=pl.lit(0.0), gt_x=pl.lit(0.0),
                                                  gt_y=pl.lit(0.0))
        _write(df, run / "predictions" / f"{method}__default.parquet", "predictions")
    for method, variant, est in (("sa", "concat-lstm-distance", a["est"]), ("floor_speed", "default", a["floor"])):
        df = _per_step(ag, est, "est")
        agg = df.group_by("idx").agg(pl.col("est").mean().alias("score_ade"), pl.col("est").last().alias("score_fde"))
        df = df.join(agg, on="idx").with_columns(method=pl.lit(method), variant=pl.lit(variant),
                                                  pred_method=pl.lit("predictor"), pred_variant=pl.lit("default"))
        _write(df, run / "diagnostics" / f"{method}__{variant}.parquet", "diagnostics")
    return run


@pytest.fixture(scope="module")
def run(tmp_path_factory, arrays):
    return _build(tmp_path_factory.mktemp("ts"), arrays)


def _mask(a: dict, **kw) -> np.ndarray:
    ag = a["agents"]
    m = np.asarray(ag["split"] == "test")
    for k, v in kw.items():
        m &= np.asarray(ag[k] == v)
    return m


def _table_i(m: pl.DataFrame) -> pl.DataFrame:
    return m.filter((pl.col("paper_table") == "I") & (pl.col("agent_group") == "all")
                    & pl.col("error_kind").is_in(["ade", "fde"]))


# ------------------------------------------------------------------ the assignment


def test_assign_per_dataset_location_and_named(run):
    data = run.parent / "data"
    w = pl.DataFrame({"sample_id": [12, 18, 26, 13], "dataset": ["interaction", "interaction", "sind", "interaction"],
                      "record": ["A_000", "B_000", "S_000", "A_000"]})
    d = TS.assign(w, "dataset")
    assert dict(zip(d["sample_id"], d["test_set"])) == {12: "interaction", 13: "interaction", 18: "interaction",
                                                        26: "sind"}
    loc = TS.assign(w, "location", data)
    assert loc.sort("sample_id").rows() == [(12, "interaction", "A", 0), (13, "interaction", "A", 0),
                                            (18, "interaction", "B", 0), (26, "sind", "S", 0)]
    named = TS.assign(w, {"B only": {"location": "B"}, "INT": {"dataset": "interaction"}, "S": {"record": "S_000"}},
                      data)
    assert named.rows() == [(18, "interaction", "B only", 0), (12, "interaction", "INT", 1),
                            (13, "interaction", "INT", 1), (18, "interaction", "INT", 1), (26, "sind", "S", 2)]
    assert TS.order(named) == {"B only": 0, "INT": 1, "S": 2}


def test_assign_refuses_what_it_cannot_place(run):
    data = run.parent / "data"
    w = pl.DataFrame({"sample_id": [12, 26], "dataset": ["interaction", "sind"], "record": ["A_000", "S_000"]})
    with pytest.raises(ValueError, match=r"1 test window\(s\) belong to no test set \(first: sample_id 26, "
                                         r"dataset sind, location S, record S_000\)"):
        TS.assign(w, {"A": {"location": "A"}}, data)
    with pytest.raises(ValueError, match=r"set 'ALL' spans datasets \['interaction', 'sind'\]"):
        TS.assign(w, {"ALL": {}}, data)
    with pytest.raises(ValueError, match=r"\['C'\] match no test window"):
        TS.assign(w, {"A": {"location": "A"}, "S": {"dataset": "sind"}, "C": {"location": "C"}}, data)
    with pytest.raises(ValueError, match="needs the windows' samples table"):
        TS.assign(w, "location", None)
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['loc'\]"):
        TS.check_spec({"A": {"loc": "A"}})


def test_config_checks_test_sets():
    ok = {"evaluate": {"test_sets": {"GL": {"location": "DR_USA_Intersection_GL"}, "EP0": {"location": ["x", "y"]}}}}
    validate_config(Path("c.toml"), ok)
    validate_config(Path("c.toml"), {"evaluate": {"test_sets": "location"}})
    with pytest.raises(ConfigError, match=r'c.toml: \[evaluate\] test_sets = "place": .*allowed: one of "dataset", '
                                          r'"location" or a table'):
        validate_config(Path("c.toml"), {"evaluate": {"test_sets": "place"}})
    with pytest.raises(ConfigError, match=r"c.toml: \[evaluate\] test_sets.GL: unknown key\(s\) \['scenario'\]"):
        validate_config(Path("c.toml"), {"evaluate": {"test_sets": {"GL": {"scenario": "x"}}}})


# ------------------------------------------------------------------ evaluate


def test_default_is_one_set_per_dataset_and_unchanged(run, arrays, tmp_path):
    m = evaluate(run, n_boot=20, seed=3)
    assert (m["test_set"] == m["dataset"]).all()
    assert set(m["test_set"]) == {"interaction", "sind"}
    # the same numbers, bootstrap included, as the metrics of the joined rows without any test-set column
    old = compute_metrics(load_joined(run).drop("record"), n_boot=20, seed=3)
    assert m.equals(old)
    sets = pl.read_parquet(run / "test_sets.parquet")
    assert sets.height == 18 and set(sets["test_set"]) == {"interaction", "sind"}
    r = _table_i(m).filter((pl.col("method") == "sa") & (pl.col("dataset") == "interaction")
                           & (pl.col("error_kind") == "fde")).row(0, named=True)
    mask = _mask(arrays, dataset="interaction")
    assert r["n"] == 28
    assert r["sas"] == pytest.approx(M.sas(arrays["err"][mask, -1], arrays["est"][mask, -1]), abs=1e-12)


def test_per_location_metrics_are_each_locations_own(run, arrays):
    m = evaluate(run, n_boot=20, seed=3, test_sets="location")
    t = _table_i(m)
    assert sorted(set(t.select("dataset", "test_set").rows())) == [("interaction", "A"), ("interaction", "B"),
                                                                   ("sind", "S")]
    for loc, n in (("A", 12), ("B", 16), ("S", 8)):
        mask = _mask(arrays, location=loc)
        for kind, e, s in (("ade", arrays["err"][mask].mean(1), arrays["est"][mask].mean(1)),
                           ("fde", arrays["err"][mask, -1], arrays["est"][mask, -1])):
            r = t.filter((pl.col("method") == "sa") & (pl.col("test_set") == loc)
                         & (pl.col("error_kind") == kind)).row(0, named=True)
            assert r["n"] == n
            assert r["sas"] == pytest.approx(M.sas(e, s), abs=1e-12)
            assert r["aucoc"] == pytest.approx(M.aucoc(e, s), abs=1e-12)
            assert r["mean_error"] == pytest.approx(e.mean(), abs=1e-12)
    # per-step rows (Table V) and agent groups (Table VI) are per test set too
    v = m.filter((pl.col("paper_table") == "V") & (pl.col("test_set") == "B") & (pl.col("error_kind") == "step2"))
    mask = _mask(arrays, location="B")
    assert v["sas"].item() == pytest.approx(M.sas(arrays["err"][mask, 1], arrays["est"][mask, 1]), abs=1e-12)
    assert m.filter(pl.col("paper_table") == "VI")["test_set"].unique().sort().to_list() == ["A", "B", "S"]
    # the trajectories (predictor and constant velocity) per test set
    tr = trajectory_errors(run)
    cv_b = tr.filter((pl.col("method") == "cv") & (pl.col("test_set") == "B")).row(0, named=True)
    assert cv_b["n"] == 16 and cv_b["dataset"] == "interaction"
    assert cv_b["ade"] == pytest.approx(arrays["cv"][mask].mean(1).mean(), abs=1e-12)
    assert cv_b["fde"] == pytest.approx(arrays["cv"][mask, -1].mean(), abs=1e-12)
    # one view answers per test set
    con = connect(run)
    got = dict(con.execute("SELECT test_set, count(*) FROM test_sets GROUP BY 1").fetchall())
    assert got == {"A": 6, "B": 8, "S": 4}
    assert con.execute("SELECT count(DISTINCT test_set) FROM metrics WHERE dataset = 'interaction'").fetchone()[0] == 2


def test_named_sets_may_overlap(run, arrays):
    m = evaluate(run, n_boot=0, test_sets={"B": {"location": "B"}, "INT": {"dataset": "interaction"},
                                           "SinD": {"dataset": "sind"}})
    t = _table_i(m).filter((pl.col("method") == "floor_speed") & (pl.col("error_kind") == "fde"))
    got = dict(zip(t["test_set"], t["sas"]))
    for name, mask in (("B", _mask(arrays, location="B")), ("INT", _mask(arrays, dataset="interaction")),
                       ("SinD", _mask(arrays, dataset="sind"))):
        assert got[name] == pytest.approx(M.sas(arrays["err"][mask, -1], arrays["floor"][mask, -1]), abs=1e-12)
    assert TS.order(TS.read(run)) == {"B": 0, "INT": 1, "SinD": 2}


# ------------------------------------------------------------------ calibrate


def test_calibrate_per_test_set_new_location_is_a_shift_set(run, arrays):
    evaluate(run, n_boot=0, test_sets="location")
    res = calibrate(run, alphas=[0.2], bounds_alphas=[0.2], modes=["joint"], n_boot=0, force=True)
    cov = res["coverage"].filter((pl.col("agent_group") == "all") & (pl.col("calibration") == "global")
                                 & (pl.col("method") == "sa"))
    shift = dict(zip(cov["test_set"], cov["shift"]))
    # A shares its location with the calib windows; B is a new location of the same dataset; SinD has no calib rows
    assert shift == {"A": False, "B": True, "S": True}
    assert (cov.filter(pl.col("test_set") != "S")["dataset"] == "interaction").all()
    cal = np.asarray(arrays["agents"]["split"] == "calib")
    q = C.fit_bounds(arrays["err"][cal], arrays["est"][cal], 0.2, "joint", 1e-3)
    for loc in ("A", "B"):
        mask = _mask(arrays, location=loc)
        want = C.coverage(arrays["err"][mask], C.radius(arrays["est"][mask], q, 1e-3))["joint_coverage"]
        r = cov.filter(pl.col("test_set") == loc).row(0, named=True)
        assert r["n"] == mask.sum() and r["joint_coverage"] == pytest.approx(want, abs=1e-12)
    b = res["bounds"].filter((pl.col("method") == "sa") & (pl.col("step") == 1))
    assert dict(b.group_by("test_set").len().iter_rows()) == {"A": 12, "B": 16, "S": 8}
    for t in ("alarms", "slices"):
        assert set(res[t]["test_set"]) == {"A", "B", "S"}, t
    lines = summary(res["coverage"], res["alarms"], alpha=0.2).splitlines()[2:]
    assert [ln.split()[0] for ln in lines if " sa " in ln] == ["A", "B", "S"]
    assert sum(" sa " in ln for ln in lines) == 3 and all("(shift)" in ln for ln in lines if ln.startswith("B "))


# ------------------------------------------------------------------ the report


def test_headline_and_verdict_per_test_set_in_config_order(run, arrays):
    from satp.report.results import headline
    from satp.report.verdict import headline_tables, verdict_items

    m = evaluate(run, n_boot=0, test_sets={"B": {"location": "B"}, "A": {"location": "A"},
                                           "SinD": {"dataset": "sind"}})
    calibrate(run, alphas=[0.2], bounds_alphas=[0.2], modes=["joint"], n_boot=0, force=True)
    h = headline(run, m, None, alpha=0.2)
    assert h.test_splits() == [("B", "test"), ("A", "test"), ("SinD", "test")]
    items = [t for t, _ in verdict_items(h)]
    mask = _mask(arrays, location="B")
    sa = M.sas(arrays["err"][mask, -1], arrays["est"][mask, -1])
    fl = M.sas(arrays["err"][mask, -1], arrays["floor"][mask, -1])
    want = (f"B (test), SAS FDE: best learned self-awareness method Ours (self-awareness) [concat-lstm-distance] "
            f"{sa:.3f} (one seed)")
    assert any(t.startswith(want) for t in items), items
    assert any(t.startswith("B (test), SAS FDE") and f" {fl:.3f} (one seed)" in t for t in items)
    pa, ca = arrays["err"][mask].mean(1).mean(), arrays["cv"][mask].mean(1).mean()
    assert f"B (test), the predictor's trajectories: ADE {pa:.3f} m against {ca:.3f} m: it beats constant velocity" \
        in " ".join(items)
    cov = [t for t in items if t.startswith("Conformal coverage")]
    assert [t.split(":")[0] for t in cov] == ["Conformal coverage, B (shift set", "Conformal coverage, A (in distribution)",
                                              "Conformal coverage, SinD (shift set"]
    traj = headline_tables(h)[0]
    assert traj.header == ["method", "B ADE", "B FDE", "A ADE", "A FDE", "SinD ADE", "SinD FDE", "seeds"]
    assert traj.rows[0][:3] == ["Predictor (GRIP++-style)", f"{pa:.3f}", f"{arrays['err'][mask, -1].mean():.3f}"]

"""``[joint] seeds`` (issue 29 item 4): one single-stage model per seed in RUN_DIR/joint-seed<k>, its cache,
predictions (``joint__seed<k>``) and diagnostics (``...-joint-seed<k>``) one commit per seed, and the report's
seed grouping folds the seeds into one row, mean [min-max], with the joint's budget rows beside it."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

import satp.commit as C
import satp.engine.frozen as F
import satp.stages.joint as J
import satp.stages.sa as S
from satp.contracts.layout import RunLayout
from satp.eval.evaluate import evaluate
from satp.io import file_hash, read_parquet_metadata
from satp.models.sa import SAConfig
from satp.pipeline import stages as R
from satp.report.budget import render_budgets, training_budgets
from satp.report.results import headline, spread, steps_of
from satp.report.tables import render_table
from satp.report.verdict import headline_tables
from tests.conftest import TINY_GRIP

KW = dict(lam=0.1, epochs=1, batch_size=6, device="cpu", grip_config=TINY_GRIP, sa_config=SAConfig(gf_hidden=8, hidden=8),
          quiet=True)
BASE = "concat-lstm-distance-joint"


@pytest.fixture(scope="module")
def two_seeds(tiny_cached_run):
    """The tiny run with joint seeds 0 and 1 trained (name_seed), and the commits each training made."""
    r = tiny_cached_run / "run"
    commits, real = [], C.Commit.commit

    def spy(self, *a, **k):
        commits.append({rel: dict(e) for rel, e in self.entries.items()})
        return real(self, *a, **k)

    mp = pytest.MonkeyPatch()
    mp.setattr(C.Commit, "commit", spy)
    try:
        res = [J.train_joint(tiny_cached_run / "data", r, seed=s, name_seed=True, **KW) for s in (0, 1)]
    finally:
        mp.undo()
    return tiny_cached_run, res, commits


def test_each_seed_is_its_own_model_and_tables_in_one_commit(two_seeds):
    root, res, commits = two_seeds
    r = root / "run"
    assert [x["variant"] for x in res] == [f"{BASE}-seed0", f"{BASE}-seed1"]
    assert not (r / "joint").exists()  # the single-seed folder is not written by a multi-seed run
    for k, c in enumerate(commits):
        assert c[f"joint-seed{k}"]["new"]
        assert c[f"predictions/joint__seed{k}.parquet"]["new"] and c[f"diagnostics/sa__{BASE}-seed{k}.parquet"]["new"]
        assert not any(f"seed{1 - k}" in rel for rel in c)  # a seed's commit leaves the other seed alone
    assert len(commits) == 2 and not list(r.glob(".joint-seed*"))
    d = {k: pl.read_parquet(r / "diagnostics" / f"sa__{BASE}-seed{k}.parquet") for k in (0, 1)}
    for k in (0, 1):
        p = pl.read_parquet(r / "predictions" / f"joint__seed{k}.parquet")
        assert set(p["variant"]) == {f"seed{k}"} and set(d[k]["pred_variant"]) == {f"seed{k}"}
        assert set(d[k]["variant"]) == {f"{BASE}-seed{k}"} and set(d[k]["pred_method"]) == {"joint"}
        assert p.join(d[k], on=["sample_id", "slot", "step"], how="inner").height == p.height == d[k].height
        ck = r / f"joint-seed{k}" / "best.pt"
        assert read_parquet_metadata(r / "predictions" / f"joint__seed{k}.parquet")["joint_checkpoint_hash"] == \
            file_hash(ck)
        assert F.load_joint_adapter(r, "cpu", f"{BASE}-seed{k}")[1]["checkpoint_hash"] == file_hash(ck)
        assert RunLayout(r).sa_checkpoint(f"{BASE}-seed{k}") == ck
    assert file_hash(r / "joint-seed0" / "best.pt") != file_hash(r / "joint-seed1" / "best.pt")
    assert not np.array_equal(d[0]["est"].to_numpy(), d[1]["est"].to_numpy())  # two seeds, two models
    S.diagnose_sa(r, f"{BASE}-seed1", "cpu")  # the entry point recomputes seed 1's table from its own model
    assert pl.read_parquet(r / "diagnostics" / f"sa__{BASE}-seed1.parquet").equals(d[1])
    ctx = R.Ctx(config_path=root / "x.toml", config={}, out=root, report_dir=root / "report")
    assert R._joint_outputs(ctx) == [r / "joint", r / "joint-seed0", r / "joint-seed1",
                                     r / "predictions" / "joint__seed0.parquet", r / "predictions" / "joint__seed1.parquet",
                                     r / "diagnostics" / f"sa__{BASE}-seed0.parquet",
                                     r / "diagnostics" / f"sa__{BASE}-seed1.parquet"]


def test_a_seed_skips_when_up_to_date_and_retrains_alone(two_seeds):
    root, _, _ = two_seeds
    r = root / "run"
    again = J.train_joint(root / "data", r, seed=1, name_seed=True, **KW)
    assert again["skipped"] and again["variant"] == f"{BASE}-seed1"
    before = file_hash(r / "diagnostics" / f"sa__{BASE}-seed0.parquet")
    J.train_joint(root / "data", r, seed=1, name_seed=True, force=True, **KW)
    assert file_hash(r / "diagnostics" / f"sa__{BASE}-seed0.parquet") == before  # seed 0's table untouched


def test_the_report_folds_the_joint_seeds_into_one_row_mean_min_max(two_seeds):
    root, _, _ = two_seeds
    r = root / "run"
    metrics = evaluate(r, n_boot=0)
    m = metrics.filter(pl.col("variant").str.starts_with(BASE) & (pl.col("agent_group") == "all")
                       & pl.col("error_kind").is_in(["ade", "fde"]))
    assert set(m["variant"]) == {f"{BASE}-seed0", f"{BASE}-seed1"} and set(m["paper_table"]) == {"IV"}
    h = headline(r, metrics, training_budgets(r))
    rows = h.sas.filter((pl.col("method") == "sa") & (pl.col("base") == BASE))
    assert rows.height == m.select("dataset", "split", "error_kind").unique().height  # one row per cell, not per seed
    for row in rows.iter_rows(named=True):
        per = m.filter((pl.col("dataset") == row["dataset"]) & (pl.col("split") == row["split"])
                       & (pl.col("error_kind") == row["error_kind"]))["sas"].to_list()
        assert row["n_seeds"] == 2 and row["seeds"] == [0, 1]
        assert row["mean"] == pytest.approx(sum(per) / 2, rel=1e-12)
        assert (row["min"], row["max"]) == (min(per), max(per))
        assert spread(row) == f"{row['mean']:.3f} [{min(per):.3f}-{max(per):.3f}]"
    b = h.budgets.filter(pl.col("method") == "joint").sort("variant")
    assert b["variant"].to_list() == ["seed0", "seed1"] and set(b["base"]) == {"default"}
    assert steps_of(h.budgets, "sa", BASE) == (int(b["steps"].min()), bool(b["under_trained"].any()))
    sas_table = headline_tables(h)[-1]
    [row] = [x for x in sas_table.rows if x[0].endswith(f"[{BASE}]")]
    test_cells = rows.filter(pl.col("split") == "test")
    assert row[-2] == "2" and all("[" in c for c in row[2:2 + 2 * test_cells["dataset"].n_unique()])
    iv = render_table(metrics, "IV")  # the paper's table keeps one row per seed (docs/budgets.md)
    assert [iv.count(f"Single-stage (weighting) [{BASE}-seed{k}]</th>") for k in (0, 1)] == [1, 1]
    budgets = render_budgets(training_budgets(r))
    assert [budgets.count(f"<td>Single-stage (weighting) [seed{k}]</td>") for k in (0, 1)] == [1, 1]


def test_replay_and_the_online_api_find_each_seeds_model(two_seeds):
    from satp.cli.replay import check_variant, trained_sa_variants
    from satp.online.methods import load_method

    root, _, _ = two_seeds
    r = root / "run"
    assert trained_sa_variants(r) == [f"{BASE}-seed0", f"{BASE}-seed1"]  # the tiny run trained no two-stage one
    check_variant(r, "sa", f"{BASE}-seed1")
    with pytest.raises(ValueError, match="seed2: .* has no trained SA variant"):
        check_variant(r, "sa", f"{BASE}-seed2")
    m = load_method(r, "sa", f"{BASE}-seed1", "cpu")
    assert (m.variant, m.pred_method) == (f"{BASE}-seed1", "joint")


def test_calibrate_refuses_the_splits_each_joint_seed_trained_on(two_seeds):
    from satp.eval.calibrate import check_calib_split, trainer_splits

    root, _, _ = two_seeds
    r = root / "run"
    assert {k: v for k, v in trainer_splits(r).items() if k.startswith("joint")} == {
        "joint-seed0": ("train", "val"), "joint-seed1": ("train", "val")}
    with pytest.raises(ValueError, match=r"split 'val' was used to train or select predictor, joint-seed0, joint-seed1 "):
        check_calib_split(r, "val")
    check_calib_split(r, "calib")

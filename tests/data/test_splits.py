"""Split specs (satp.data.splits): the calib split, unknown records, empty-split refusal and time-block splits."""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import pytest

from satp.data.splits import SPLITS, Block, SplitPlan, SplitSpec, overlaps_splits
from satp.contracts.window_store import WindowStore
from satp.data.windows import build_windows
from tests.windows_helpers import agent_rows, random_record, write_record

H, F = 6, 6


# -- record level ---------------------------------------------------------------------------------------
def test_record_fractions_with_calib():
    recs = [("sind", f"r{i:02d}") for i in range(10)]
    a = SplitSpec(fractions={"train": 0.5, "val": 0.1, "calib": 0.2, "test": 0.2}).assign(recs)
    assert [a[r] for r in recs] == ["train"] * 5 + ["val"] + ["calib"] * 2 + ["test"] * 2
    # the default 0.6 / 0.1 / 0.1 / 0.2 gives every split a record (satp synth sind's default of 10 records)
    d = SplitSpec().assign(recs)
    assert [d[r] for r in recs] == ["train"] * 6 + ["val"] + ["calib"] + ["test"] * 2


@pytest.mark.parametrize("n,counts", [(4, (1, 1, 1, 1)), (5, (2, 1, 1, 1)), (8, (4, 1, 1, 2)), (23, (14, 2, 2, 5))])
def test_default_fractions_give_every_split_a_record_when_there_are_enough(n, counts):
    recs = [("sind", f"r{i:02d}") for i in range(n)]
    a = list(SplitSpec().assign(recs).values())
    assert tuple(a.count(s) for s in ("train", "val", "calib", "test")) == counts
    assert a == sorted(a, key=["train", "val", "calib", "test"].index)  # still cut in record order


def test_records_calib_from_toml(tmp_path):
    (tmp_path / "s.toml").write_text('test_only = ["interaction"]\nrecords = { r3 = "calib", "sind/r2" = "val" }\n'
                                     '[fractions]\ntrain = 1.0\n')
    a = SplitSpec.from_file(tmp_path / "s.toml").assign([("sind", f"r{i}") for i in range(1, 5)] + [("interaction", "VA")])
    assert a == {("sind", "r1"): "train", ("sind", "r2"): "val", ("sind", "r3"): "calib", ("sind", "r4"): "train",
                 ("interaction", "VA"): "test"}


@pytest.mark.parametrize("key", ["r9", "sind/r9", "interaction/r1"])
def test_unknown_record_name_is_an_error(key):
    with pytest.raises(ValueError, match=rf"unknown record\(s\) \['{key}'\]"):
        SplitSpec(records={key: "test"}).assign([("sind", "r1"), ("sind", "r2")])


def test_unknown_record_in_splits_file_fails_build_windows(tmp_path):
    for r in range(3):
        write_record(tmp_path, random_record(np.random.default_rng(r), 4, 20, record=f"r{r}"), record=f"r{r}")
    (tmp_path / "s.json").write_text(json.dumps({"records": {"r0": "train", "r1": "val", "typo": "test"}}))
    with pytest.raises(ValueError, match=r"unknown record\(s\) \['typo'\]; the data has \['sind/r0'"):
        build_windows(tmp_path, splits=tmp_path / "s.json")


def test_empty_val_split_refused_naming_fractions_and_records(tmp_path):
    for r in range(3):  # 3 records, default 0.6 / 0.1 / 0.1 / 0.2: too few for 4 splits: 2 train, 0 val, 1 test
        write_record(tmp_path, random_record(np.random.default_rng(r), 4, 20, record=f"r{r}"), record=f"r{r}")
    with pytest.raises(ValueError) as e:
        build_windows(tmp_path)
    msg = str(e.value)
    assert "the val split is empty" in msg and "'val': 0.1" in msg and "'sind/r0': 'train'" in msg
    assert "'sind/r2': 'test'" in msg and not (tmp_path / "windows").exists()
    with pytest.raises(ValueError, match="the train and val splits are empty"):
        build_windows(tmp_path, splits={"records": {"r0": "test", "r1": "test", "r2": "calib"}})
    rep = build_windows(tmp_path, require_splits=())  # test-only / assessment data
    assert rep["samples_per_split"]["val"] == 0 and rep["samples_per_split"]["train"] > 0


def test_bad_spec_values():
    for kw, match in [({"mode": "blocks"}, "splits.mode"), ({"order": "random"}, "splits.order"),
                      ({"block_s": 0}, "splits.block_s"), ({"records": {"a": "holdout"}}, "split must be one of")]:
        with pytest.raises(ValueError, match=match):
            SplitSpec.from_obj(kw)
    with pytest.raises(ValueError, match="unknown key"):
        SplitSpec.from_obj({"block": 60})
    with pytest.raises(ValueError, match="unknown split name"):
        SplitSpec(fractions={"train": 0.5, "holdout": 0.5}).assign([("sind", "a")])


# -- time blocks ------------------------------------------------------------------------------------------
def test_window_splits_hand_worked():
    # 3 blocks of 10 frames: train, train, test; gap 4; windows of H = F = 2 (frames t0-1 .. t0+2)
    blocks = [Block("d", "r", 0, 0, 10, "train"), Block("d", "r", 1, 10, 20, "train"), Block("d", "r", 2, 20, 30, "test")]
    plan = SplitPlan({("d", "r"): "time_block"}, {("d", "r"): blocks}, gap=4, hz=2.0, frame0={("d", "r"): 0})
    fr0 = np.arange(1, 28)
    got = plan.window_splits("d", "r", fr0, 2, 2)
    exp = {t: ("train" if t + 2 <= 19 else ("test" if t - 1 >= 24 else "")) for t in fr0}
    assert got.tolist() == [exp[t] for t in fr0]
    assert got.tolist()[:17] == ["train"] * 17  # crossing the train/train boundary at frame 10 is fine


def _long_records(tmp_path, n_rec: int, minutes: float) -> None:
    n = int(minutes * 60 * 2)
    for r in range(n_rec):
        fr = np.arange(n)
        df = pl.concat([agent_rows(f"A{a}", fr, fr * 0.5 + 3 * a, np.sin(fr / 20.0) + a, record=f"rec{r}",
                                   agent_type=["car", "pedestrian", "bicycle"][a]) for a in range(3)])
        write_record(tmp_path, df, record=f"rec{r}")


def _spans(st: WindowStore, hz: float) -> pl.DataFrame:
    return st.samples.select("record", "split", (pl.col("t0") - (H - 1) / hz).alias("lo"),
                             (pl.col("t0") + F / hz).alias("hi")).sort("record", "lo")


@pytest.mark.parametrize("order", ["interleave", "sequential"])
def test_time_block_windows_never_overlap_another_split(tmp_path, order):
    _long_records(tmp_path, 2, 10.0)
    spec = {"mode": "time_block", "block_s": 60.0, "order": order,
            "fractions": {"train": 0.6, "val": 0.1, "calib": 0.1, "test": 0.2}}
    rep = build_windows(tmp_path, max_agents=4, splits=spec)
    st = WindowStore(tmp_path / "windows")
    hz = st.meta["hz"]
    per = rep["samples_per_split"]
    assert all(per[s] > 0 for s in SPLITS) and sum(per.values()) == rep["n_samples"] == len(st)
    assert rep["gap_dropped"] > 0 and rep["records_per_split"]["time_block"] == 2
    blocks = st.meta["blocks"]
    assert len(blocks) == 20 and {b["split"] for b in blocks} == set(SPLITS)
    assert [sum(b["split"] == s for b in blocks) for s in SPLITS] == [12, 2, 2, 4]
    if order == "sequential":  # train blocks first, then val, calib, test
        assert [b["split"] for b in blocks] == ["train"] * 12 + ["val"] * 2 + ["calib"] * 2 + ["test"] * 4
    else:  # interleaved: some test block lies before the last train block
        names = [b["split"] for b in blocks]
        assert names.index("test") < len(names) - 1 - names[::-1].index("train")
    sp = _spans(st, hz)
    window_s = (H + F) / hz
    for rec in ("rec0", "rec1"):  # every pair of windows of different splits: separated by a whole window length
        d = sp.filter(pl.col("record") == rec)
        lo, hi, s = d["lo"].to_numpy(), d["hi"].to_numpy(), d["split"].to_numpy()
        diff = s[:, None] != s[None, :]
        sep = np.maximum(lo[None, :] - hi[:, None], lo[:, None] - hi[None, :])  # > 0: disjoint
        assert (sep[diff] >= window_s).all(), sep[diff].min()
        # and no window straddles blocks of two splits: it lies in blocks of its own split only
        for split in SPLITS:
            others = [x for x in SPLITS if x != split]
            m = s == split
            assert not overlaps_splits(st.meta, "sind", rec, lo[m], hi[m] - 1e-9, others).any()
    # the index agrees with the samples
    idx = st.index.join(st.samples.select("sample_id", pl.col("split").alias("s2")), on="sample_id")
    assert (idx["split"] == idx["s2"]).all()


def test_time_block_gap_s_widens_the_gap_and_explicit_records_stay_whole(tmp_path):
    _long_records(tmp_path, 2, 6.0)
    spec = {"mode": "time_block", "block_s": 60.0, "gap_s": 20.0, "records": {"rec1": "test"},
            "fractions": {"train": 0.5, "val": 0.25, "calib": 0.25}}
    rep = build_windows(tmp_path, max_agents=4, splits=spec)
    st = WindowStore(tmp_path / "windows")
    assert st.meta["assignment"] == {"sind/rec0": "time_block", "sind/rec1": "test"}
    assert set(st.samples.filter(pl.col("record") == "rec1")["split"]) == {"test"}
    sp = _spans(st, st.meta["hz"]).filter(pl.col("record") == "rec0")
    lo, hi, s = sp["lo"].to_numpy(), sp["hi"].to_numpy(), sp["split"].to_numpy()
    ch = np.flatnonzero(s[1:] != s[:-1])
    assert len(ch) and (lo[ch + 1] - hi[ch] >= 20.0).all()
    assert st.meta["gap_frames"] == 40 and rep["samples_per_split"]["val"] > 0


def test_time_block_spec_round_trip_and_default_is_record_level():
    spec = SplitSpec.from_obj({"mode": "time_block", "block_s": 30, "order": "sequential"})
    assert spec.to_dict()["mode"] == "time_block" and spec.block_s == 30.0
    assert "mode" not in SplitSpec().to_dict()  # record-level specs keep their old manifest form
    assert SplitSpec.from_obj(spec.to_dict()) == spec

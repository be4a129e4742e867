"""Tests of satp.data.windows (build_windows), satp.data.splits and the windows CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import polars as pl
import pytest
import torch
from typer.testing import CliRunner

from satp.contracts import schemas
from satp.contracts.agents import AGENT_GROUPS
from satp.data.splits import SplitSpec
from satp.contracts.window_store import ARRAYS, WindowStore
from satp.data.windows import DEFAULT_NEIGHBOR_RADIUS, build_windows
from satp.engine.batches import WindowsDataset
from tests.windows_helpers import agent_rows, random_record, write_record

H, F = 6, 6


def simple_windows(df: pl.DataFrame, t0: float, hz: float = 2.0, history: int = H, future: int = F):
    """Independent per-agent loop: {track_id: dict(hist, fut, hmask, fmask, heading)} plus origin."""
    rows = {(r["track_id"], r["frame"]): r for r in df.iter_rows(named=True)}
    k0 = round(t0 * hz)
    present = sorted({tid for (tid, k) in rows if k == k0})
    origin = np.mean([[rows[(a, k0)]["x"], rows[(a, k0)]["y"]] for a in present], axis=0)
    out = {}
    for a in present:
        ks = list(range(k0 - history + 1, k0 + future + 1))
        pos, m, hd = [], [], []
        for k in ks:
            r = rows.get((a, k))
            m.append(r is not None)
            pos.append([r["x"] - origin[0], r["y"] - origin[1]] if r else [0.0, 0.0])
            if r is None:
                hd.append(0.0)
            elif r["heading"] is not None:
                hd.append(math.atan2(math.sin(r["heading"]), math.cos(r["heading"])))
            elif r["vx"] is not None:
                hd.append(math.atan2(r["vy"], r["vx"]))
            else:
                hd.append(0.0)
        pos = np.array(pos)
        d = np.zeros((history, 2))
        for i in range(1, history):
            if m[i] and m[i - 1]:
                d[i] = pos[i] - pos[i - 1]
        out[a] = dict(hist=pos[:history], fut=pos[history:], hmask=np.array(m[:history]),
                      fmask=np.array(m[history:]), heading=np.array(hd[:history]), d=d)
    return out, origin


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    d = tmp_path_factory.mktemp("win")
    rng = np.random.default_rng(1)
    dfs = {}
    for r in range(3):
        df = random_record(rng, 25, 50, record=f"r{r}")
        write_record(d, df, record=f"r{r}")
        dfs[f"r{r}"] = df
    rep = build_windows(d, max_agents=40, require_splits=())
    return d, dfs, rep


def test_tensors_match_independent_loop(built):
    d, dfs, rep = built
    st = WindowStore(d / "windows")
    smp, idx = st.samples, st.index
    assert rep["n_samples"] == len(st) == smp.height and rep["agents_dropped"] == 0
    for sid in [0, 7, 33, smp.height // 2, smp.height - 1]:
        s = smp.row(sid, named=True)
        exp, origin = simple_windows(dfs[s["record"]], s["t0"])
        np.testing.assert_allclose(st.array("origin")[sid], origin, atol=1e-9)
        rows = idx.filter(pl.col("sample_id") == sid)
        assert sorted(rows["track_id"].to_list()) == sorted(exp)
        assert st.array("present")[sid].sum() == len(exp) == s["n_agents"]
        for r in rows.iter_rows(named=True):
            v, e = r["slot"], exp[r["track_id"]]
            np.testing.assert_allclose(st.array("hist_xy")[sid, :, :, v].T, e["hist"], atol=1e-6)
            np.testing.assert_allclose(st.array("fut_xy")[sid, :, :, v].T, e["fut"], atol=1e-6)
            np.testing.assert_array_equal(st.array("fut_mask")[sid, :, v], e["fmask"])
            f = st.array("features")[sid, :, :, v]
            np.testing.assert_allclose(f[:2].T, e["d"], atol=1e-5)
            np.testing.assert_allclose(f[2], e["heading"], atol=1e-6)
            np.testing.assert_array_equal(f[3], e["hmask"].astype(np.float32))
            is_t = bool(e["hmask"].all() and e["fmask"].all())
            assert st.array("target")[sid, v] == is_t == r["is_target"]
            assert AGENT_GROUPS[st.array("group")[sid, v]] == r["agent_group"]
        empty = ~st.array("present")[sid]
        assert (st.array("group")[sid][empty] == -1).all()
        assert not st.array("features")[sid][:, :, empty].any()


def test_index_and_meta_contract(built):
    d, _, rep = built
    st = WindowStore(d / "windows")
    schemas.load("windows_index").validate(st.index, source="index.parquet")
    meta = st.meta
    assert meta["neighbor_radius"] == DEFAULT_NEIGHBOR_RADIUS and meta["max_hop"] == 2 and meta["hz"] == 2.0
    for name in ARRAYS:
        assert list(st.array(name).shape) == meta["shapes"][name]
    assert st.array("features").shape == (rep["n_samples"], 4, H, 40)
    assert st.index.height == int(st.array("present").sum()) == rep["agents_kept"]
    assert int(st.array("target").sum()) == rep["targets"] == st.samples["n_targets"].sum()
    # slots are filled from 0 without holes
    p = st.array("present")
    assert (p.sum(1) == np.argmin(np.c_[p, np.zeros(len(p), bool)], axis=1)).all()
    assert json.loads((d / "windows" / "build_report.json").read_text())["n_samples"] == rep["n_samples"]


def test_heading_fallback_and_appear_leave(tmp_path):
    df = pl.concat([
        agent_rows("A", range(0, 12), np.arange(12.0), 0.0, vx=None, vy=None, heading=None),  # heading -> 0
        agent_rows("B", range(3, 12), 5.0, np.arange(9.0), vx=0.0, vy=2.0, heading=None),  # appears at k=3
        agent_rows("C", range(0, 8), 1.0, 1.0, vx=1.0, vy=0.0, heading=4.0),  # leaves at k=8, heading wrapped
    ])
    write_record(tmp_path, df)
    rep = build_windows(tmp_path, max_agents=4, require_splits=())
    st = WindowStore(tmp_path / "windows")
    assert rep["n_samples"] == 1  # 12 frames -> one t0 at k=5
    slot = {r["track_id"]: r["slot"] for r in st.index.iter_rows(named=True)}
    f = st.array("features")[0]
    np.testing.assert_allclose(f[2, :, slot["A"]], 0.0)
    np.testing.assert_allclose(f[2, :, slot["B"]], [0, 0, 0, np.pi / 2, np.pi / 2, np.pi / 2], atol=1e-6)
    np.testing.assert_allclose(f[2, :, slot["C"]], 4.0 - 2 * np.pi, atol=1e-6)
    np.testing.assert_array_equal(f[3, :, slot["B"]], [0, 0, 0, 1, 1, 1])
    np.testing.assert_allclose(f[1, :, slot["B"]], [0, 0, 0, 0, 1, 1], atol=1e-6)  # dy 0 next to unobserved
    np.testing.assert_array_equal(st.array("fut_mask")[0, :, slot["C"]], [1, 1, 0, 0, 0, 0])
    np.testing.assert_allclose(st.array("fut_xy")[0, :, 2:, slot["C"]], 0.0)  # never filled in
    tgt = st.array("target")[0]
    assert tgt[slot["A"]] and not tgt[slot["B"]] and not tgt[slot["C"]]
    # policy t0: observed at t0 and some future observed
    build_windows(tmp_path, max_agents=4, target_policy="t0", require_splits=())
    tgt = WindowStore(tmp_path / "windows").array("target")[0]
    assert tgt[slot["A"]] and tgt[slot["B"]] and tgt[slot["C"]]


def test_more_agents_than_slots(tmp_path):
    rng = np.random.default_rng(3)
    pos = rng.uniform(-30, 30, size=(10, 2))
    df = pl.concat([agent_rows(f"A{i}", range(12), pos[i, 0], pos[i, 1], 0.0, 0.0) for i in range(10)])
    write_record(tmp_path, df)
    rep = build_windows(tmp_path, max_agents=4, require_splits=())
    st = WindowStore(tmp_path / "windows")
    centre = pos.mean(0)
    nearest = np.argsort(np.linalg.norm(pos - centre, axis=1))[:4]
    rows = st.index.sort("slot")
    assert rows["track_id"].to_list() == [f"A{i}" for i in nearest]  # slots ordered by distance
    np.testing.assert_allclose(st.array("origin")[0], pos[nearest].mean(0), atol=1e-9)
    assert st.samples["n_dropped"].to_list() == [6]
    assert rep["agents_dropped"] == 6 and rep["samples_with_dropped"] == 1 and rep["max_dropped_in_sample"] == 6
    assert rep["agents_kept"] == 4


def test_short_record_and_empty_frames(tmp_path):
    write_record(tmp_path, agent_rows("A", range(11), 0.0, 0.0, record="short"), record="short")  # 5.5 s
    # frames 0..15, nobody at k=7 and k=9 (an empty frame): no sample at those t0
    fr = [k for k in range(16) if k not in (7, 9)]
    write_record(tmp_path, pl.concat([agent_rows("B", fr, np.array(fr, float), 0.0, record="gap"),
                                      agent_rows("C", fr, 0.0, np.array(fr, float), record="gap")]), record="gap")
    rep = build_windows(tmp_path, splits={"records": {"short": "train", "gap": "train"}}, require_splits=())
    assert rep["records_too_short"] == ["sind/short"]
    smp = WindowStore(tmp_path / "windows").samples
    assert smp["record"].unique().to_list() == ["gap"]
    assert smp["t0"].to_list() == [2.5, 3.0, 4.0]  # t0 k in 5..9 except the empty k=7, 9
    assert rep["empty_t0"] == 2
    st = WindowStore(tmp_path / "windows")
    np.testing.assert_array_equal(st.array("features")[0, 3, :, 0], [1, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(st.array("fut_mask")[0, :, 0], [1, 0, 1, 0, 1, 1])  # k=7, 9 masked
    assert not st.array("target")[0].any()


def test_stride_and_manifest_skip(tmp_path):
    write_record(tmp_path, random_record(np.random.default_rng(5), 8, 40))
    rep = build_windows(tmp_path, stride=4, max_agents=16, require_splits=())
    t0 = WindowStore(tmp_path / "windows").samples["t0"].to_numpy()
    assert np.all(np.diff(t0 * 2) % 4 == 0)
    assert build_windows(tmp_path, stride=4, max_agents=16, require_splits=())["skipped"] is True
    rep2 = build_windows(tmp_path, stride=2, max_agents=16, require_splits=())
    assert rep2["skipped"] is False and rep2["n_samples"] > rep["n_samples"]
    assert WindowStore(tmp_path / "windows").meta["stride"] == 2


def test_bad_input_named(tmp_path):
    df = agent_rows("A", [0, 1, 1, 2], 0.0, 0.0)
    path = write_record(tmp_path, df)
    with pytest.raises(ValueError, match=r"part-0.parquet: rows \[1, 2\].*duplicate"):
        build_windows(tmp_path, require_splits=())
    df = agent_rows("A", range(12), 0.0, 0.0).with_columns(pl.when(pl.col("frame") == 4).then(9.0)
                                                            .otherwise(pl.col("t")).alias("t"))
    write_record(tmp_path, df)
    with pytest.raises(ValueError, match=r"rows \[4\]: column 't'"):
        build_windows(tmp_path, require_splits=())
    assert path.exists()


# --- splits -------------------------------------------------------------------------------------------

def test_split_rule_paper_and_overrides():
    recs = [("sind", f"rec{i:02d}") for i in range(23)] + [("interaction", "VA_000"), ("interaction", "VA_001")]
    a = SplitSpec().assign(recs)
    sind = [a[r] for r in recs[:23]]
    # the paper's 16 train+val records and 7 held out (2 of them calib, for satp calibrate)
    assert sind.count("train") == 14 and sind.count("val") == 2 and sind.count("calib") == 2 and sind.count("test") == 5
    assert sind == ["train"] * 14 + ["val"] * 2 + ["calib"] * 2 + ["test"] * 5  # sorted records, in order
    assert a[("interaction", "VA_000")] == a[("interaction", "VA_001")] == "test"
    b = SplitSpec.from_obj({"records": {"rec22": "train", "sind/rec00": "test"}, "test_only": []}).assign(recs)
    assert b[("sind", "rec22")] == "train" and b[("sind", "rec00")] == "test"
    assert b[("interaction", "VA_000")] == "train"  # 2 records: round(0.4) = 0 test, too few for 4 splits
    per_ds = SplitSpec(fractions={"sind": {"train": 0.5, "test": 0.5}}).assign(recs[:4])
    assert list(per_ds.values()) == ["train", "train", "test", "test"]
    with pytest.raises(ValueError, match="sum to 1"):
        SplitSpec(fractions={"train": 0.5}).assign(recs)
    with pytest.raises(ValueError, match="split must be one of"):
        SplitSpec(records={"r": "dev"})


def test_split_files(tmp_path):
    (tmp_path / "s.toml").write_text('test_only = []\n[fractions]\ntrain = 0.5\nval = 0.0\ntest = 0.5\n'
                                     '[records]\n"b" = "val"\n')
    (tmp_path / "s.json").write_text(json.dumps({"records": {"b": "val"}, "test_only": [],
                                                 "fractions": {"train": 0.5, "val": 0.0, "test": 0.5}}))
    recs = [("sind", r) for r in "abcde"]
    ta, ja = SplitSpec.from_file(tmp_path / "s.toml").assign(recs), SplitSpec.from_obj(tmp_path / "s.json").assign(recs)
    assert ta == ja and ta[("sind", "b")] == "val"
    assert [ta[("sind", r)] for r in "acde"] == ["train", "train", "test", "test"]
    (tmp_path / "bad.toml").write_text("records = [")
    with pytest.raises(ValueError, match="bad.toml"):
        SplitSpec.from_file(tmp_path / "bad.toml")


def test_no_record_in_two_splits(tmp_path):
    rng = np.random.default_rng(7)
    for i in range(5):
        write_record(tmp_path, random_record(rng, 6, 20, record=f"s{i}"), record=f"s{i}")
    write_record(tmp_path, random_record(rng, 6, 20, record="VA_000", dataset="interaction"),
                 dataset="interaction", record="VA_000")
    rep = build_windows(tmp_path, max_agents=8, require_splits=())
    st = WindowStore(tmp_path / "windows")
    for tab in (st.samples, st.index):
        per = tab.group_by("dataset", "record").agg(pl.col("split").n_unique().alias("n"))
        assert per["n"].max() == 1
    assert set(st.samples.filter(pl.col("dataset") == "interaction")["split"]) == {"test"}
    assert sum(rep["samples_per_split"].values()) == rep["n_samples"]
    ids = {s: set(st.sample_ids(s)) for s in ("train", "val", "test")}
    assert not (ids["train"] & ids["test"]) and not (ids["train"] & ids["val"])


# --- torch --------------------------------------------------------------------------------------------

def test_dataloader_two_workers(built):
    d, _, _ = built
    torch.set_num_threads(1)
    ds = WindowsDataset(d / "windows", split="train")
    dl = torch.utils.data.DataLoader(ds, batch_size=8, num_workers=2, shuffle=False)
    ids, feats = [], []
    for b in dl:
        ids.append(b["sample_id"])
        feats.append(b["features"])
    ids = torch.cat(ids).numpy()
    np.testing.assert_array_equal(ids, ds.ids)
    np.testing.assert_array_equal(torch.cat(feats).numpy(), WindowStore(d / "windows").array("features")[ids])


# --- CLI ----------------------------------------------------------------------------------------------

def test_cli_build_windows(tmp_path):
    from satp.cli import app

    write_record(tmp_path, random_record(np.random.default_rng(9), 5, 20))
    (tmp_path / "s.json").write_text(json.dumps({"records": {"r0": "val"}}))
    res = CliRunner().invoke(app, ["build-windows", str(tmp_path), "--max-agents", "8", "--neighbor-radius", "12.5",
                                   "--splits", str(tmp_path / "s.json"), "--allow-empty"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output[res.output.index("{"):])
    st = WindowStore(tmp_path / "windows")
    assert out["n_samples"] == len(st) and st.meta["neighbor_radius"] == 12.5
    assert set(st.samples["split"]) == {"val"}
    help_ = CliRunner().invoke(app, ["build-windows", "--help"])
    assert "Example:" in help_.output


def test_deterministic_bytes(tmp_path):
    import hashlib

    rng = np.random.default_rng(11)
    for r in range(2):
        write_record(tmp_path, random_record(rng, 12, 30, record=f"r{r}"), record=f"r{r}")
    digests = []
    for _ in range(2):
        build_windows(tmp_path, max_agents=8, force=True, require_splits=())
        w = tmp_path / "windows"
        names = [f"{k}.npy" for k in ARRAYS] + ["index.parquet", "samples.parquet", "meta.json"]
        digests.append({n: hashlib.sha256((w / n).read_bytes()).hexdigest() for n in names})
    assert digests[0] == digests[1]

"""Partly observed agents through every masked path, and the boundary rules.

Fixtures: :func:`tests._dummies.make_windows` with ``target_policy="t0"``
(targets with missing history steps and futures cut short). References are
numpy loops over the raw window arrays. Boundaries: the graph radius
(a distance exactly equal to the radius is *not* a neighbour), the truncated
last line (a complete last line without a final newline is kept), and the
split override precedence (``dataset/record`` over ``record`` over
``test_only`` over the fraction rule).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import satp.engine.batches as B
from satp.stages.cache import cache_predictor
from satp.contracts.cache_store import CacheStore
from satp.contracts.graph import fixed_graph
from satp.data.ingest import ingest_sind
from satp.models.base import GripAdapter
from satp.models.cv import ConstantVelocity
from satp.models.grip import GripConfig, GripPredictor
from satp.models.sa import SAConfig, SAModule
from satp.stages.joint import JointModel
from satp.data.splits import SplitSpec
from satp.contracts.tables import scan
from satp.contracts.window_store import WindowStore
from tests import _reference as R
from tests._dummies import make_windows
from tests.data.test_ingest_sind import VEH_HEADER, veh_row, write

torch.set_num_threads(1)
V, T_H, T_F = 6, 6, 6


@pytest.fixture(scope="module")
def partial(tmp_path_factory):
    path = make_windows(tmp_path_factory.mktemp("partial") / "windows", n_samples=8, V=V, seed=7,
                        target_policy="t0")
    store = WindowStore(path)
    s, v = np.nonzero(np.asarray(store.array("target")))
    a = {k: np.asarray(store.array(k)) for k in ("features", "hist_xy", "fut_xy", "fut_mask")}
    ref = {
        "s": s, "v": v,
        "hist": a["hist_xy"][s, :, :, v].transpose(0, 2, 1),  # (M, T_h, 2) relative to the sample origin
        "fut": a["fut_xy"][s, :, :, v].transpose(0, 2, 1),
        "hmask": a["features"][s, 3, :, v] > 0.5,
        "fmask": a["fut_mask"][s, :, v].astype(bool),
        "disp": a["features"][s, :2, -1, v].astype(np.float64),
    }
    ref["last"] = ref["hist"][:, -1:]
    return path, store, ref


def test_fixture_is_partly_observed(partial):
    _, _, r = partial
    assert (~r["hmask"].all(1)).sum() >= 3 and (~r["fmask"].all(1)).sum() >= 3
    assert r["hmask"][:, -1].all() and r["fmask"].any(1).all()  # observed at t0 and at >= 1 future step
    # unobserved steps hold 0 in the windows, i.e. not 0 relative to the last observed position
    assert np.abs((r["hist"] - r["last"])[~r["hmask"]]).min() > 0.1


# -- cache -----------------------------------------------------------------------------------------
def test_cache_zeroes_unobserved_history(partial, tmp_path):
    path, store, r = partial
    torch.manual_seed(0)
    cache_predictor(P_gru(), path, tmp_path / "cache", quiet=True)
    c = CacheStore(tmp_path / "cache")
    assert c.index["sample_id"].to_list() == r["s"].tolist() and c.index["slot"].to_list() == r["v"].tolist()
    hist = np.asarray(c.array("hist"), dtype=np.float64)
    for n in range(len(r["s"])):
        for t in range(T_H):
            want = (r["hist"][n, t] - r["last"][n, 0]) if r["hmask"][n, t] else np.zeros(2)
            np.testing.assert_allclose(hist[n, t], want, atol=1e-5)
    # observed future steps: gt relative to the last observed position; err = Eq. 1 there
    gt, pred, err = (np.asarray(c.array(k), dtype=np.float64) for k in ("gt", "pred", "err"))
    m = r["fmask"]
    np.testing.assert_allclose(gt[m], (r["fut"] - r["last"])[m], atol=1e-5)
    np.testing.assert_allclose(err[m], np.hypot(*(pred - gt)[m].T), atol=1e-5)


def P_gru():
    from satp.models.simple import GRUPredictor

    return GRUPredictor(hidden=4).eval()


# -- predictor loss and evaluation over cut futures --------------------------------------------------
def test_batch_loss_and_evaluate_mask_cut_futures(partial):
    _, store, r = partial
    ids = np.sort(store.sample_ids())
    cv = ConstantVelocity(T_F)
    k = np.arange(1, T_F + 1)[None, :, None]
    err = np.linalg.norm(r["disp"][:, None] * k - (r["fut"] - r["last"]), axis=-1)  # (M, T_f)
    m = r["fmask"]
    loss = B.batch_loss(cv, B.gather_batch(store, ids))
    assert float(loss) == pytest.approx(err[m].sum() / m.sum(), rel=1e-5)
    assert abs(err[m].sum() / m.sum() - err.mean()) > 1e-2  # the mask changes the value
    res = B.evaluate(cv, store, ids, batch_size=3)
    ade = np.mean([err[n][m[n]].mean() for n in range(len(err))])
    fde = err[m[:, -1], -1].mean()
    assert res["ade"] == pytest.approx(ade, rel=1e-5) and res["fde"] == pytest.approx(fde, rel=1e-5)
    assert res["n_agents"] == len(err)
    np.testing.assert_allclose(res["step_err"], [err[m[:, t], t].mean() for t in range(T_F)], rtol=1e-5)


def test_joint_losses_mask_cut_futures(partial):
    """Eq. 4's two terms on a batch with cut futures: both averaged over the valid steps only."""
    _, store, r = partial
    torch.manual_seed(0)
    gcfg = GripConfig(num_node=V, channels=8, hidden=6, n_blocks=1, future=T_F)
    adapter = GripAdapter(GripPredictor(gcfg), 15.0, 2)
    sa = SAModule(SAConfig(feature_dim=8, history=T_H, future=T_F, gf_hidden=4, hidden=6))
    with torch.no_grad():
        sa.decoder.bias.fill_(2.0)
    jm = JointModel(adapter, sa).eval()
    batch = B.gather_batch(store, np.sort(store.sample_ids()))
    with torch.no_grad():
        l_tp, l_sa = jm.losses(batch)
        out = adapter.predict(batch, "target")
    est = R.sa_forward(sa, out.feature, out.pred_rel)[..., 0].numpy()
    err = np.linalg.norm(out.pred_rel.double().numpy() - (r["fut"] - r["last"]), axis=-1)
    m = r["fmask"]
    assert float(l_tp) == pytest.approx(err[m].mean(), rel=1e-5)
    assert float(l_sa) == pytest.approx(np.abs(err - est)[m].mean(), rel=1e-4)
    assert abs(np.abs(err - est)[m].mean() - np.abs(err - est).mean()) > 1e-2


# -- graph radius ------------------------------------------------------------------------------------
def test_graph_radius_is_exclusive():
    # agent 1 exactly 5 m from agent 0 (3-4-5), agent 2 4.5 m from agent 0, agent 3 far away
    pos = torch.tensor([[[0.0, 0.0], [3.0, 4.0], [0.0, -4.5], [20.0, 0.0]]])
    assert torch.cdist(pos, pos)[0, 0, 1].item() == 5.0  # exactly on the radius in float32
    A = fixed_graph(pos, torch.ones(1, 4, dtype=torch.bool), radius=5.0, max_hop=2)[0]
    # hops: 0-2 one hop; 1 and 3 isolated. deg = agents within 2 hops, itself included: 2, 1, 2, 1
    want = np.zeros((3, 4, 4))
    want[0] = np.diag([0.5, 1.0, 0.5, 1.0])
    want[1, 0, 2] = want[1, 2, 0] = 0.5
    np.testing.assert_allclose(A.numpy(), want, atol=1e-7)
    # just inside the radius the pair is a neighbour: 1 joins 0 (one hop) and 2 (two hops)
    A2 = fixed_graph(pos, torch.ones(1, 4, dtype=torch.bool), radius=5.0 + 1e-4, max_hop=2)[0].numpy()
    assert A2[1, 0, 1] == pytest.approx(1 / 3) and A2[2, 1, 2] == pytest.approx(1 / 3)


def test_graph_radius_exclusive_for_absent_and_chain():
    # a chain exactly r apart has no edges at all; an absent agent on top of a present one gets no edge
    # either, only its own hop-0 self-loop (GRIP++'s matrix_power(A, 0) = identity), unless switched off
    pos = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [4.0, 0.0], [0.0, 0.0]]])
    present = torch.tensor([[True, True, True, False]])
    A = fixed_graph(pos, present, radius=2.0, max_hop=2)[0].numpy()
    np.testing.assert_allclose(A[0], np.diag([1.0, 1.0, 1.0, 1.0]))
    assert not A[1:].any()
    A = fixed_graph(pos, present, radius=2.0, max_hop=2, empty_self_loops=False)[0].numpy()
    np.testing.assert_allclose(A[0], np.diag([1.0, 1.0, 1.0, 0.0]))
    assert not A[1:].any()


# -- truncated last line -----------------------------------------------------------------------------
def _ingest(tmp_path, text: str) -> tuple[dict, list]:
    write(tmp_path / "raw" / "C" / "r" / "Veh_smoothed_tracks.csv", text)
    ingest_sind(tmp_path / "raw", tmp_path / "data")
    rep = json.loads((tmp_path / "data" / "ingest_report.json").read_text())["files"]
    rep = rep["sind/C/r/Veh_smoothed_tracks.csv"]
    assert rep["rows_read"] == rep["rows_written"] + rep["rows_rejected"]
    frames = scan(tmp_path / "data" / "tracks").collect().sort("frame")["frame"].to_list()
    return rep, frames


N_FIELDS = len(VEH_HEADER.split(","))


@pytest.mark.parametrize("eol", ["\n", "\r\n"])
def test_complete_last_line_without_newline_is_kept(tmp_path, eol):
    text = eol.join([VEH_HEADER, veh_row(1, 0), veh_row(1, 1), veh_row(1, 2)])  # no final newline
    assert not text.endswith("\n") and text.rsplit("\n", 1)[-1].count(",") + 1 == N_FIELDS
    rep, frames = _ingest(tmp_path, text)
    assert "truncated_last_line" not in rep["reasons"]
    assert (rep["rows_read"], rep["rows_written"], rep["rows_rejected"]) == (3, 3, 0)
    assert frames == [0, 1, 2]


def test_complete_last_line_with_empty_last_field_is_kept(tmp_path):
    last = veh_row(1, 1).rsplit(",", 1)[0] + ","  # all fields present, the last one empty
    assert last.count(",") + 1 == N_FIELDS
    rep, frames = _ingest(tmp_path, "\n".join([VEH_HEADER, veh_row(1, 0), last]))
    assert "truncated_last_line" not in rep["reasons"] and rep["rows_written"] == 2 and frames == [0, 1]


def test_last_line_one_field_short_without_newline_is_truncated(tmp_path):
    short = veh_row(1, 1).rsplit(",", 1)[0]  # N_FIELDS - 1 fields
    assert short.count(",") + 1 == N_FIELDS - 1
    rep, frames = _ingest(tmp_path, "\n".join([VEH_HEADER, veh_row(1, 0), short]))
    assert rep["reasons"] == {"truncated_last_line": 1} and rep["examples"]["truncated_last_line"] == [3]
    assert rep["rows_written"] == 1 and frames == [0]


# -- split override precedence -----------------------------------------------------------------------
RECORDS = [("sind", "r1"), ("sind", "r2"), ("sind", "r3"), ("sind", "r4"), ("sind", "r5"), ("other", "r1"),
           ("interaction", "VA"), ("interaction", "VB")]


@pytest.mark.parametrize("order", ["record_first", "dataset_first"])
def test_split_dataset_record_key_beats_record_key(order):
    items = [("r1", "val"), ("sind/r1", "test"), ("interaction/VA", "train")]
    recs = dict(items if order == "record_first" else items[::-1])
    a = SplitSpec(records=recs, fractions={"train": 0.5, "val": 0.0, "test": 0.5},
                  test_only=("interaction",)).assign(RECORDS)
    assert a[("sind", "r1")] == "test"  # "sind/r1" is the more specific key
    assert a[("other", "r1")] == "val"  # "r1" applies to every dataset's record r1 without its own key
    assert a[("interaction", "VA")] == "train"  # an explicit record beats test_only
    assert a[("interaction", "VB")] == "test"
    # the explicit records are outside the fraction rule: r2..r5 are cut 2 / 0 / 2
    assert [a[("sind", f"r{i}")] for i in range(2, 6)] == ["train", "train", "test", "test"]


def test_split_precedence_from_file(tmp_path):
    (tmp_path / "s.toml").write_text('test_only = ["interaction"]\n[records]\n"sind/r1" = "test"\n"r1" = "val"\n'
                                     '"interaction/VA" = "train"\n')
    a = SplitSpec.from_file(tmp_path / "s.toml").assign(RECORDS)
    assert (a[("sind", "r1")], a[("other", "r1")], a[("interaction", "VA")]) == ("test", "val", "train")


def test_split_record_key_alone_applies():
    a = SplitSpec(records={"r1": "val"}, test_only=("interaction",)).assign([("sind", "r1"), ("interaction", "r1")])
    assert a == {("sind", "r1"): "val", ("interaction", "r1"): "val"}
    assert math.isclose(sum(SplitSpec().fractions.values()), 1.0)

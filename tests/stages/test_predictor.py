"""Stage 1 predictor: parameter count, packed decoding, masked loss, CV baseline, training and resume."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

import satp.eval.bench as BE
import satp.engine.frozen as F
import satp.engine.batches as B
import satp.stages.predictor as P
from satp.contracts.paths import run_data_dir
from satp.device import resolve
from satp.io import git_commit, read_json
from satp.models.base import GripAdapter, Predictor
from satp.models.cv import ConstantVelocity, cv_rel
from satp.models.grip import GripConfig, GripPredictor, count_parameters
from satp.engine.training import load_checkpoint
from satp.contracts.window_store import WindowStore
from tests._dummies import make_windows

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("pred") / "data"
    make_windows(d / "windows", n_samples=24, V=12, seed=3)
    return d


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory):
    run = tmp_path_factory.mktemp("run") / "run"
    res = P.train_predictor(data, run, epochs=2, batch_size=4, seed=0, device="cpu", quiet=True)
    return run, res


def test_published_configuration_has_496302_parameters():
    assert count_parameters(GripPredictor(GripConfig())) == 496_302


def test_packed_decoding_equals_all_slots(data):
    torch.manual_seed(0)
    store = WindowStore(data / "windows")
    ad = GripAdapter(GripPredictor(GripConfig(num_node=12)), 15.0, 2).eval()
    batch = B.gather_batch(store, np.arange(8))
    with torch.no_grad():
        for slots in ("present", "target"):
            a = ad.predict(batch, slots)
            b = ad.predict(batch, slots, all_slots=True)
            assert torch.equal(a.idx, b.idx)
            assert a.idx.numel() == int(batch[slots].sum())
            torch.testing.assert_close(a.pred_rel, b.pred_rel, rtol=0, atol=1e-6)
            torch.testing.assert_close(a.feature, b.feature, rtol=0, atol=1e-6)
    assert a.feature.shape == (int(batch["target"].sum()), 6, 64)


def test_device_auto_picks_cpu_here():
    if torch.cuda.is_available():
        pytest.skip("CUDA present")
    assert resolve("auto").type == "cpu"


def test_loss_is_mean_distance_on_target_agents_only(data):
    torch.manual_seed(1)
    store = WindowStore(data / "windows")
    ad = GripAdapter(GripPredictor(GripConfig(num_node=12)), 15.0, 2).eval()
    batch = B.gather_batch(store, np.arange(6))
    with torch.no_grad():
        loss = float(B.batch_loss(ad, batch))
        out = ad.predict(batch, "target")
        pw, gw = B.to_world(batch, out)
        assert loss == pytest.approx(np.linalg.norm(pw - gw, axis=-1).mean(), abs=1e-4)
        # moving the future of non-target agents changes nothing
        other = batch["present"] & ~batch["target"]
        assert other.any()
        b2 = dict(batch)
        b2["fut_xy"] = batch["fut_xy"] + 50.0 * other[:, None, None, :]
        assert float(B.batch_loss(ad, b2)) == loss
        b3 = dict(batch)
        b3["fut_xy"] = batch["fut_xy"] + 50.0 * batch["target"][:, None, None, :]
        assert float(B.batch_loss(ad, b3)) > loss + 10


def test_constant_velocity_extrapolates_last_displacement(data):
    store = WindowStore(data / "windows")
    batch = B.gather_batch(store, np.arange(4))
    cv = ConstantVelocity(6)
    assert isinstance(cv, Predictor)
    out = cv.predict(batch, "target")
    feats = batch["features"].numpy()
    b, v = np.divmod(out.idx.numpy(), 12)
    d = feats[b, :2, -1, v]  # (N, 2)
    np.testing.assert_array_equal(out.pred_rel.numpy(), (d[:, None, :] * np.arange(1, 7)[None, :, None]).astype(np.float32))
    np.testing.assert_allclose(cv_rel(np.array([[1.0, -2.0]]), 3)[0], [[1, -2], [2, -4], [3, -6]])
    assert out.feature.shape == (len(b), 6, 0)


def test_training_writes_checkpoints_with_provenance(data, trained):
    run, res = trained
    pdir = run / "predictor"
    for f in ("best.pt", "last.pt", "config.json", "train_log.jsonl", "manifest.json"):
        assert (pdir / f).exists(), f
    assert read_json(run / "run.json")["data_dir"] == os.path.relpath(data, run)  # relative to the run folder
    assert run_data_dir(run) == data
    ck = load_checkpoint(pdir / "best.pt")
    m = ck["meta"]
    assert m["grip_config"]["num_node"] == 12 and m["grip_config"]["max_hop"] == 2
    assert m["train_config"]["epochs"] == 2 and m["train_config"]["batch_size"] == 4
    assert m["data_hash"] == B.data_hash(data / "windows") and m["data_hash"].startswith("tree:")
    assert m["git_commit"] == git_commit()
    log = [read_json_line for read_json_line in (pdir / "train_log.jsonl").read_text().splitlines()]
    assert len(log) == 2
    hist = res["history"]
    assert [h["epoch"] for h in hist] == [1, 2]
    assert res["best"]["val_ade"] == min(h["val_ade"] for h in hist)
    assert ck["epoch"] == res["best"]["epoch"]
    model, meta = F.load_predictor(run, device="auto")
    assert not model.training and meta["checkpoint_hash"] == res["best_checkpoint_hash"]
    if not torch.cuda.is_available():
        assert model.device.type == "cpu"
    ev = B.evaluate(model, WindowStore(data / "windows"), WindowStore(data / "windows").sample_ids("val"))
    assert ev["ade"] == pytest.approx(res["best"]["val_ade"], abs=1e-9)


def test_matching_manifest_skips_and_force_retrains(data, trained):
    run, res = trained
    again = P.train_predictor(data, run, epochs=2, batch_size=4, seed=0, device="cpu", quiet=True)
    assert again["skipped"] and again["best"] == res["best"]
    forced = P.train_predictor(data, run, epochs=2, batch_size=4, seed=0, device="cpu", quiet=True, force=True)
    assert not forced["skipped"]
    assert forced["best"]["val_ade"] == res["best"]["val_ade"]  # deterministic on CPU
    assert len((run / "predictor" / "train_log.jsonl").read_text().splitlines()) == 2


def test_interrupted_training_resumes_to_identical_weights(data, trained, tmp_path, monkeypatch):
    ref_run, _ = trained
    ref = load_checkpoint(ref_run / "predictor" / "last.pt")["model"]
    n_train = len(WindowStore(data / "windows").sample_ids("train"))
    per_epoch = -(-n_train // 4)
    real = B.batch_loss
    calls = {"n": 0}

    def dying(adapter, batch):
        calls["n"] += 1
        if calls["n"] > per_epoch:
            raise KeyboardInterrupt("simulated kill in epoch 2")
        return real(adapter, batch)

    monkeypatch.setattr(P, "batch_loss", dying)
    with pytest.raises(KeyboardInterrupt):
        P.train_predictor(data, tmp_path, epochs=2, batch_size=4, seed=0, device="cpu", quiet=True)
    assert load_checkpoint(tmp_path / ".predictor.new" / "last.pt")["epoch"] == 0
    assert not (tmp_path / "predictor").exists()  # training writes beside it until it finishes
    monkeypatch.setattr(P, "batch_loss", real)
    res = P.train_predictor(data, tmp_path, epochs=2, batch_size=4, seed=0, device="cpu", quiet=True)
    assert res["epochs_run"] == 1
    got = load_checkpoint(tmp_path / "predictor" / "last.pt")["model"]
    assert got.keys() == ref.keys()
    for k in ref:
        assert torch.equal(got[k], ref[k]), k


def test_frame_fn_predicts_every_present_agent(trained, data):
    run, _ = trained
    model, meta = F.load_predictor(run, device="cpu")
    frame = BE.predictor_frame_fn(model, meta, "cpu")
    batch = B.gather_batch(WindowStore(data / "windows"), np.array([5]))
    out = frame(batch)
    assert out.idx.tolist() == batch["present"][0].nonzero().squeeze(1).tolist()
    ref = BE.predictor_frame_fn(model, meta, "cpu", all_slots=True)(batch)
    torch.testing.assert_close(out.pred_rel, ref.pred_rel, rtol=0, atol=1e-6)


def test_adapter_accepts_a_collated_windows_dataset_batch(data):
    from torch.utils.data import DataLoader

    from satp.engine.batches import WindowsDataset

    torch.manual_seed(2)
    store = WindowStore(data / "windows")
    ad = GripAdapter(GripPredictor(GripConfig(num_node=12)), 15.0, 2).eval()
    ids = store.sample_ids("test")
    dl_batch = next(iter(DataLoader(WindowsDataset(store, ids=ids), batch_size=len(ids))))
    with torch.no_grad():
        a = ad.predict(dl_batch, "target")
        b = ad.predict(B.gather_batch(store, ids), "target")
    assert torch.equal(a.idx, b.idx)
    torch.testing.assert_close(a.pred_rel, b.pred_rel, rtol=0, atol=1e-5)
    assert torch.equal(dl_batch["sample_id"], torch.tensor(np.array(ids)))


def test_fused_inference_decoders_equal_the_modules():
    """decode_packed's fused inference path (all decoders at once) equals running each Seq2Seq module."""
    from satp.models.grip import GripPredictor, fused_seq2seq

    torch.manual_seed(3)
    m = GripPredictor().eval()
    feat, last = torch.randn(9, 6, 64), torch.randn(9, 1, 2)
    with torch.no_grad():
        fused = fused_seq2seq(m.decoders, feat, last, 6)
        modules = torch.stack([d(feat, last, 6) for d in m.decoders])
        assert torch.allclose(fused, modules, atol=1e-5, rtol=0)
        assert torch.allclose(m.decode_packed(feat, last), modules.mean(0), atol=1e-5, rtol=0)
    # with grad (training) the modules themselves run
    out = m.decode_packed(feat, last)
    assert out.requires_grad

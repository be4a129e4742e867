"""satp bench-inference: structure and parameter counts of the efficiency table (never timing values)."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
import torch

from satp.contracts import schemas
from satp.eval.bench import bench_inference
from satp.io import read_parquet_metadata
from satp.models.ae import AEConfig, HistoryDecoder
from satp.models.grip import GripConfig, GripPredictor, count_parameters
from satp.models.mu import MUConfig, MUPredictor
from satp.engine.training import load_checkpoint
from satp.contracts.window_store import WindowStore
from tests.stages.test_baselines import MEMBERS, build_run


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    data, run = build_run(tmp_path_factory.mktemp("bench"))
    df = bench_inference(run, frames=4, threads=1, device="cpu", warmup=1, quiet=True)
    return data, run, df


def test_efficiency_table_schema_and_methods(bench):
    _, run, df = bench
    disk = pl.read_parquet(run / "efficiency.parquet")
    schemas.load("efficiency").validate(disk)
    assert disk.columns == schemas.load("efficiency").names
    assert disk["method"].to_list() == ["predictor", "mu", "mc_dropout", "ensemble", "ae", "predictor"]
    # every method eagerly (like for like), then the predictor through its inference plan (the online path)
    assert disk["path"].to_list() == ["eager"] * 5 + ["plan"]
    assert set(disk["device"]) == {"cpu"} and set(disk["threads"]) == {1}
    assert (disk["ms_p90"] >= disk["ms_per_frame"]).all() and (disk["ms_per_frame"] > 0).all()
    assert read_parquet_metadata(run / "efficiency.parquet")["frames"] == 4


def test_parameter_counts_exact(bench):
    _, run, df = bench
    p = dict(zip(df["method"], df["params"]))
    assert df.filter(pl.col("method") == "predictor")["params"].n_unique() == 1  # both paths: one model
    ck = load_checkpoint(run / "predictor" / "best.pt")
    n_pred = count_parameters(GripPredictor(GripConfig(**ck["meta"]["grip_config"])))
    mu_cfg = MUConfig.from_dict(load_checkpoint(run / "baselines" / "mu" / "best.pt")["meta"]["mu_config"])
    ae_cfg = AEConfig(**load_checkpoint(run / "baselines" / "ae" / "best.pt")["meta"]["ae_config"])
    assert p["predictor"] == n_pred
    assert p["mc_dropout"] == n_pred
    assert p["ensemble"] == MEMBERS * n_pred
    assert p["mu"] == count_parameters(MUPredictor(mu_cfg))
    assert p["ae"] == n_pred + count_parameters(HistoryDecoder(ae_cfg))


def test_agents_per_frame_is_mean_present_of_timed_frames(bench):
    data, run, df = bench
    store = WindowStore(data / "windows")
    ids = np.resize(np.sort(store.sample_ids("test")), 5)[1:]
    expect = float(np.asarray(store.array("present"))[ids].sum(1).mean())
    assert df["agents_per_frame"].to_list() == [expect] * df.height


def test_threads_restored(bench):
    assert torch.get_num_threads() == 1  # build_run set 1; bench_inference restores it


@pytest.mark.parametrize("method", ["predictor"])
def test_plan_runner_is_the_eager_runners_function(bench, method):
    """load_runner runs the inference plan by default (path "plan"): the eager runner's outputs."""
    from satp.engine.batches import gather_batch
    from satp.stages.baselines import load_runner

    data, run, _ = bench
    store = WindowStore(data / "windows")
    eager, planned = load_runner(run, method, "cpu", plan=False), load_runner(run, method, "cpu")
    assert (eager.path, planned.path) == ("eager", "plan")
    for sid in np.sort(store.sample_ids("test"))[:3]:
        b = gather_batch(store, np.array([sid]))
        a, p = eager.fn(b, "present"), planned.fn(b, "present")
        assert torch.equal(a["idx"], p["idx"])
        torch.testing.assert_close(p["pred_rel"], a["pred_rel"], rtol=0, atol=1e-5)

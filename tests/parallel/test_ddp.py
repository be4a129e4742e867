"""fit() under DistributedDataParallel (2 CPU processes, gloo) follows the single-process loss curve."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

from satp.engine.training import GlobalBatchSampler, IndexDataset, TrainConfig, fit, load_checkpoint

N, VAL = 43, 16  # 43 = 5 batches of 8 + a last batch of 3: uneven shares of the last global batch
N_BN = 44  # BatchNorm needs >= 2 samples in every rank's share: a last batch of 4
CFG = dict(epochs=4, batch_size=8, lr=0.05, step_size=2, gamma=0.5, seed=3)


def _data():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(N_BN + VAL, 5, generator=g)
    y = x @ torch.tensor([1.0, -2.0, 0.5, 0.0, 3.0]) + 0.1 * torch.randn(N_BN + VAL, generator=g)
    return x, y


def _model(bn: bool = False) -> nn.Module:
    torch.manual_seed(0)
    layers = [nn.Linear(5, 16)] + ([nn.BatchNorm1d(16)] if bn else []) + [nn.ReLU(), nn.Linear(16, 1)]
    return nn.Sequential(*layers)


def _train(out: Path, bn: bool = False) -> dict:
    x, y = _data()
    model = _model(bn)
    calls = []

    def loss_fn(m, ids):
        return ((m(x[ids]).squeeze(-1) - y[ids]) ** 2).mean()

    def val_fn(m):
        import torch.distributed as dist

        calls.append(dist.get_rank() if dist.is_initialized() else 0)
        assert calls[-1] == 0, "validation runs on rank 0 only"
        return {"val_loss": float(((m(x[-VAL:]).squeeze(-1) - y[-VAL:]) ** 2).mean())}

    n = N_BN if bn else N
    res = fit(model, IndexDataset(torch.arange(n).numpy()), loss_fn, val_fn, out, TrainConfig(**CFG), quiet=True)
    res["val_calls"] = len(calls)
    res["state"] = {k: v.clone() for k, v in model.state_dict().items()}
    return res


def _worker(rank: int, world: int, init: str, out: str, result: str) -> None:
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    try:
        torch.set_num_threads(1)
        for bn in (False, True):  # one launch, both trainings one after the other on the same process group
            res = _train(Path(f"{out}_bn" if bn else out), bn)
            torch.save({"history": res["history"], "val_calls": res["val_calls"], "state": res["state"],
                        "dynamo": "torch._dynamo" in sys.modules}, f"{result}{'_bn' if bn else ''}.{rank}")
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def ddp(tmp_path_factory) -> tuple[Path, dict[bool, list[dict]]]:
    """One ``mp.spawn`` of 2 processes (gloo) that trains without and then with BatchNorm (each spawn starts two
    interpreters that import torch): -> (folder, {bn: every rank's result}); the checkpoints of the run without
    BatchNorm are in folder/ddp, with it in folder/ddp_bn."""
    import torch.multiprocessing as mp

    root, world = tmp_path_factory.mktemp("ddp"), 2
    res = root / "res"
    mp.spawn(_worker, args=(world, f"file://{root / 'pg'}", str(root / "ddp"), str(res)), nprocs=world, join=True)
    return root, {bn: [torch.load(f"{res}{'_bn' if bn else ''}.{r}", weights_only=False) for r in range(world)]
                  for bn in (False, True)}


def test_sampler_deals_out_the_single_process_batches():
    from satp.engine.training import make_loader

    ds = IndexDataset(torch.arange(N).numpy())
    cfg = TrainConfig(**CFG)
    for epoch in (0, 1):
        single = [b.tolist() for b in make_loader(ds, cfg, epoch)]
        shares = []
        for r in range(2):
            s = GlobalBatchSampler(ds, cfg.batch_size, cfg.seed, 2, r)
            s.set_epoch(epoch)
            shares.append((list(s), s.shares))
        assert len(shares[0][0]) == len(shares[1][0]) == len(single)
        for i, whole in enumerate(single):
            real = [b[:n] for (bs, sh) in shares for b, (n, _) in [(bs[i], sh[i])]]
            assert real[0] + real[1] == whole


def test_ddp_two_processes_match_one_process_and_the_checkpoint_loads(ddp, tmp_path):
    one = _train(tmp_path / "one")
    ranks = ddp[1][False]
    curve1 = [h["train_loss"] for h in one["history"]]
    for r in ranks:  # every rank sees the same (global) curve and rank 0's validation
        assert [h["train_loss"] for h in r["history"]] == pytest.approx(curve1, rel=1e-5)
        assert [h["val_loss"] for h in r["history"]] == pytest.approx([h["val_loss"] for h in one["history"]],
                                                                       rel=1e-5)
        assert [h["steps"] for h in r["history"]] == [h["steps"] for h in one["history"]]
    assert ranks[0]["val_calls"] == CFG["epochs"] and ranks[1]["val_calls"] == 0
    # DistributedDataParallel built and run without importing torch._dynamo (satp.engine.torch_start.ddp)
    assert [r["dynamo"] for r in ddp[1][False] + ddp[1][True]] == [False] * 4
    for k, v in one["state"].items():
        torch.testing.assert_close(ranks[0]["state"][k], v, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(ranks[1]["state"][k], ranks[0]["state"][k])
    # rank 0 wrote the checkpoints and the log once; they load in a single process
    folder = ddp[0] / "ddp"
    assert len((folder / "train_log.jsonl").read_text().splitlines()) == CFG["epochs"]
    assert json.loads((folder / "budget.json").read_text())["world_size"] == 2
    model = _model()
    model.load_state_dict(load_checkpoint(folder / "best.pt")["model"])
    last = load_checkpoint(folder / "last.pt")
    assert last["world_size"] == 2 and last["epoch"] == CFG["epochs"] - 1


def test_ddp_with_batchnorm_on_cpu_keeps_rank0_statistics_and_stays_close(ddp, tmp_path):
    one = _train(tmp_path / "one", bn=True)
    ranks = ddp[1][True]
    # per-rank batch statistics (no SyncBatchNorm on the CPU; shares of 4 samples here): the curve is not one
    # process's (measured: epoch 1 13.7 vs 12.1, epoch 4 6.4 vs 3.8), but it trains and starts alike
    c1 = [h["train_loss"] for h in one["history"]]
    c2 = [h["train_loss"] for h in ranks[0]["history"]]
    assert all(map(math.isfinite, c2)) and c2[-1] < c2[0]
    assert c2[0] == pytest.approx(c1[0], rel=0.3)
    # weights are all-reduced: equal on every rank; running statistics are rank 0's (DDP broadcasts them at
    # each forward, then each rank updates its own), which validation and the checkpoint use
    for k in ranks[0]["state"]:
        if not k.endswith(("running_mean", "running_var", "num_batches_tracked")):
            torch.testing.assert_close(ranks[1]["state"][k], ranks[0]["state"][k])
    model = _model(bn=True)
    model.load_state_dict(load_checkpoint(ddp[0] / "ddp_bn" / "best.pt")["model"])

"""Deep ensemble (Sec. IV-C): independently seeded GripPredictors; entropy across members.

Member 0 is the stage-1 predictor: a GripPredictor trained from a random initialisation and
shuffle (the run seed) under the predictor's budget, which is what every member is. Members
k = 1 .. M-1 train with seed 1000 (k + 1) + seed (initialisation and shuffle) and the same
budget into ``RUN_DIR/baselines/ensemble/member_<k>/``. Reusing the predictor saves one of the
M trainings (about 95 s of the demo's 15 minutes) and changes no member's distribution.
Trajectory: the members' mean; diagnostic: their predictive entropy.
"""

from __future__ import annotations

from pathlib import Path

import torch

from satp.contracts.layout import RunLayout, member_index
from satp.contracts.outputs import outputs_of
from satp.device import resolve
from satp.engine.batches import batch_loss
from satp.engine.frozen import load_grip_checkpoint
from satp.engine.runners import Runner, want_slots
from satp.engine.skip import train_or_skip
from satp.engine.training import TrainConfig, seed_everything
from satp.eval.uncertainty import SIGMA0, gaussian_entropy
from satp.io import make_manifest
from satp.models.grip import GripPredictor, count_parameters
from satp.stages.baselines.common import Baseline, TrainJob, entropy_tables, predictor_grip, train_grip_like



def ensemble_runner(run_dir: str | Path, device: str = "auto") -> Runner:
    """Deep ensemble: every member's forward pass in sequence (torch.vmap has no GRU batching rule).

    The fixed graph is built once and shared; the average trajectory and the
    entropy across members are returned.
    """
    dev = resolve(device)
    paths = RunLayout(run_dir).ensemble_members()
    if not paths:
        raise FileNotFoundError(f"{RunLayout(run_dir).baseline('ensemble')}: no members; run `satp train baseline ensemble`")
    loaded = [load_grip_checkpoint(p, dev) for p in paths]
    adapters = [a for a, _ in loaded]

    def fn(batch: dict, slots: str = "target") -> dict:
        with torch.no_grad():
            x, A, _ = adapters[0].inputs(batch)
            want = want_slots(batch, slots, x.device)
            outs = [a.model(x, A, want) for a in adapters]
            pos = torch.stack([o[0] for o in outs], 1).cumsum(2)  # (N, S, T, 2)
            return {"pred_rel": pos.mean(1), "idx": outs[0][2], "ent": gaussian_entropy(pos)}

    params = sum(count_parameters(a.model) for a in adapters)
    return Runner("ensemble", params, fn, {p.parent.name: m["checkpoint_hash"] for p, (_, m) in zip(paths, loaded)})


def train(job: TrainJob) -> dict:
    """Train members 1 .. ``job.members`` - 1 (each skipped when its manifest matches); member 0 is the predictor."""
    if job.members < 2:
        raise ValueError(f"ensemble: --members {job.members}: an ensemble needs at least 2 members "
                         "(member 0 is the stage-1 predictor)")
    pred = job.layout.predictor_checkpoint()
    if not pred.exists():
        raise FileNotFoundError(f"{pred}: the ensemble's member 0 is the stage-1 predictor; train it first "
                                "(satp train predictor)")
    gcfg = predictor_grip(job.run_dir, job.store.meta)
    out = job.layout.baseline("ensemble")
    for stale in out.glob("member_*"):
        k = member_index(stale)
        if k == 0 or k >= job.members:
            why = "member 0 is the stage-1 predictor" if k == 0 else f"more members than --members {job.members}"
            raise ValueError(f"{stale}: {why}; remove it")
    members = [{"member": 0, "checkpoint": str(pred), "parameters": count_parameters(GripPredictor(gcfg)),
                "skipped": True}]
    for k in range(1, job.members):
        kcfg = TrainConfig(**{**job.tcfg.to_dict(), "seed": 1000 * (k + 1) + job.seed})
        man = make_manifest("baseline-ensemble", {"windows": job.windows_hash},
                            {"grip": gcfg.to_dict(), "train": kcfg.to_dict()})

        def work(folder, kcfg=kcfg):
            seed_everything(kcfg.seed)
            return train_grip_like("ensemble", GripPredictor(gcfg), job.store, folder, kcfg,
                                   {"member_seed": kcfg.seed}, batch_loss, job.device, job.quiet)

        members.append(train_or_skip(out / f"member_{k}", man, job.force, work, kcfg,
                                     lambda: outputs_of(job.run_dir, "ensemble")))
    return {"members": members, "parameters": sum(m["parameters"] for m in members),
            "skipped": all(m["skipped"] for m in members)}


METHOD = Baseline("ensemble", train, ensemble_runner, entropy_tables("ensemble"), RunLayout.ensemble_members,
                  diagnostics=("ensemble",), uses_predictor=True, extra={"sigma0_m": SIGMA0})

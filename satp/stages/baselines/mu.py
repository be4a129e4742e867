"""MU (Sec. IV-C): the maneuver-based multimodal predictor; NMaP and the probability-weighted entropy.

K = 4 fixed semantic maneuver classes labelled from the true future (:mod:`satp.models.mu`), so
there is no number of modes to choose. Trajectory: the most probable maneuver's. Diagnostics:
``mu_nmap`` = NMaP = -max_k softmax_k in [-1, -1/K] at every step; ``mu_entropy`` = the
probability-weighted entropy of the K trajectories (:func:`satp.eval.uncertainty.gaussian_entropy`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from satp.contracts.layout import RunLayout
from satp.contracts.outputs import outputs_of
from satp.device import resolve
from satp.engine.batches import agent_rows, rel_targets
from satp.engine.frozen import load_grip_checkpoint
from satp.engine.runners import Runner, want_slots
from satp.engine.skip import train_or_skip
from satp.engine.training import seed_everything
from satp.eval.uncertainty import SIGMA0, gaussian_entropy
from satp.io import make_manifest
from satp.models.base import GripAdapter
from satp.models.grip import count_parameters
from satp.models.mu import MUConfig, MUPredictor, maneuver_labels, mu_loss
from satp.stages.baselines.common import Baseline, Tables, TrainJob, predictor_grip, train_grip_like



def mu_runner(run_dir: str | Path, device: str = "auto") -> Runner:
    """MU: the most probable maneuver's trajectory, NMaP and the probability-weighted entropy of the K maneuvers'
    trajectories (all K decoded in one pass, :meth:`MUPredictor.forward_modes`)."""
    dev = resolve(device)
    adapter, meta = load_grip_checkpoint(RunLayout(run_dir).baseline("mu") / "best.pt", dev, MUPredictor)
    model: MUPredictor = adapter.model

    def fn(batch: dict, slots: str = "target") -> dict:
        with torch.no_grad():
            x, A, _ = adapter.inputs(batch)
            disp, logits, _, idx = model.forward_modes(x, A, want_slots(batch, slots, x.device))
            pos = disp.cumsum(2)  # (N, K, T, 2)
            prob = torch.softmax(logits, 1)
            best = prob.argmax(1)
            return {"pred_rel": pos[torch.arange(len(best), device=pos.device), best], "idx": idx,
                    "nmap": -prob.max(1).values.double(), "ent": gaussian_entropy(pos, prob)}

    return Runner("mu", count_parameters(model), fn, {"mu": meta["checkpoint_hash"]})


def mu_true_maneuvers(batch: dict, idx: torch.Tensor) -> torch.Tensor:
    """(N,) true maneuver of the packed slots ``idx`` from the ground-truth future (:func:`maneuver_labels`):
    heading at t0 = features channel 2, future positions relative to t0 and fut_mask."""
    gt, mask = rel_targets(batch, idx)
    heading0 = agent_rows(batch["features"][:, 2, -1].to(idx.device), idx)
    return maneuver_labels(heading0, gt, mask)


def _mu_batch_loss(adapter: GripAdapter, batch: dict) -> torch.Tensor:
    """Trajectory loss of the true maneuver's trajectory + CE on the true maneuver (:func:`mu_loss`)."""
    x, A, _ = adapter.inputs(batch)
    model: MUPredictor = adapter.model
    feat, last, idx = model.encode_packed(x, A, batch["target"].to(x.device).bool())
    gt, mask = rel_targets(batch, idx)
    labels = mu_true_maneuvers(batch, idx)
    disp = model.decode_maneuver(feat, last, labels.clamp(min=0))  # NO_LABEL rows: decoded, skipped by the loss
    return mu_loss(disp, model.classifier(feat), labels, gt.float(), mask, model.mu_cfg.ce_weight)


def train(job: TrainJob) -> dict:
    """Train MU on the windows' train split with the predictor's budget into RUN_DIR/baselines/mu/."""
    mcfg = MUConfig(grip=predictor_grip(job.run_dir, job.store.meta), history=int(job.store.meta["history"]))
    man = make_manifest("baseline-mu", {"windows": job.windows_hash}, {"mu": mcfg.to_dict(), "train": job.tcfg.to_dict()})

    def work(folder):
        seed_everything(job.tcfg.seed)
        return train_grip_like("mu", MUPredictor(mcfg), job.store, folder, job.tcfg, {"mu_config": mcfg.to_dict()},
                               _mu_batch_loss, job.device, job.quiet)

    return train_or_skip(job.layout.baseline("mu"), man, job.force, work, job.tcfg, lambda: outputs_of(job.run_dir, "mu"))


def tables(r: dict, T: int) -> Tables:
    nm, ent = r["nmap"], r["ent"]
    return {"mu_nmap": (np.repeat(nm[:, None], T, 1), nm, nm, "mu"), "mu_entropy": (ent, ent.mean(1), ent[:, -1], "mu")}


def _checkpoints(layout: RunLayout) -> list[Path]:
    p = layout.baseline("mu") / "best.pt"
    return [p] if p.exists() else []


METHOD = Baseline("mu", train, mu_runner, tables, _checkpoints, diagnostics=("mu_nmap", "mu_entropy"),
                  extra={"sigma0_m": SIGMA0})

"""MC dropout (Sec. IV-C): the stage-1 predictor with its decoder dropout on at test time.

Nothing is trained: the stage-1 predictor was trained with dropout 0.5 in its decoders, and
``RUN_DIR/baselines/mc_dropout/config.json`` records the inference settings. Trajectory: the
mean of the samples; diagnostic: their predictive entropy.
"""

from __future__ import annotations

from pathlib import Path

import torch

from satp.contracts.layout import RunLayout
from satp.engine.frozen import load_predictor
from satp.engine.runners import Runner, flat_idx, want_slots
from satp.engine.training import load_checkpoint
from satp.eval.uncertainty import SIGMA0, gaussian_entropy
from satp.io import write_json
from satp.models.grip import GripConfig, GripPredictor, count_parameters
from satp.models.wrappers import set_mc_dropout
from satp.stages.baselines.common import Baseline, TrainJob, entropy_tables



N_SAMPLES = 5


DROPOUT_RATE = 0.5


def mc_dropout_runner(run_dir: str | Path, device: str = "auto", samples: int = N_SAMPLES,
                      rate: float = DROPOUT_RATE) -> Runner:
    """MC dropout on the stage-1 predictor: ``samples`` stochastic passes batched into one forward.

    When the encoder has no active dropout (graph_dropout = 0, the default) it is
    deterministic, so it runs once and only the decoders see the S-fold
    repeated batch (identical to S full passes); otherwise the whole input is
    repeated S times.
    """
    adapter, meta = load_predictor(run_dir, device)
    model: GripPredictor = adapter.model
    active = set_mc_dropout(model, rate)
    enc_drop = rate > 0 and any(m in active for m in model.blocks.modules())
    T = model.cfg.future

    def fn(batch: dict, slots: str = "target") -> dict:
        with torch.no_grad():
            x, A, _ = adapter.inputs(batch)
            want = want_slots(batch, slots, x.device)
            idx = flat_idx(want)
            N = len(idx)
            if enc_drop:
                disp, _, _ = model(x.repeat(samples, 1, 1, 1), A.repeat(samples, 1, 1, 1), want.repeat(samples, 1))
            else:
                g = model.encode(x, A)
                feat = model.pack(g, idx).repeat(samples, 1, 1)
                last = model.pack(x[:, :2, -1:, :], idx).repeat(samples, 1, 1)
                disp = model.decode_packed(feat, last)
            pos = disp.view(samples, N, T, 2).cumsum(2).transpose(0, 1)  # (N, S, T, 2)
            return {"pred_rel": pos.mean(1), "idx": idx, "ent": gaussian_entropy(pos)}

    ck = {"predictor": meta["checkpoint_hash"]}
    return Runner("mc_dropout", count_parameters(model), fn, ck)


def train(job: TrainJob) -> dict:
    """Record the MC-dropout settings of the trained stage-1 predictor (nothing is trained)."""
    ppath = job.layout.predictor_checkpoint()
    if job.predictor_hash is None:
        raise FileNotFoundError(f"{ppath}: mc_dropout uses the stage-1 predictor; train it first")
    gcfg = load_checkpoint(ppath)["meta"]["grip_config"]
    if gcfg["dropout"] <= 0 and gcfg.get("graph_dropout", 0) <= 0:
        raise ValueError(f"{ppath}: predictor trained without dropout (GripConfig.dropout = 0)")
    res = {"parameters": count_parameters(GripPredictor(GripConfig(**gcfg))), "samples": N_SAMPLES,
           "rate": DROPOUT_RATE, "predictor_hash": job.predictor_hash, "trained_dropout": gcfg["dropout"]}
    out = job.layout.baseline("mc_dropout")
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "config.json", res)
    return {**res, "skipped": False}


def _checkpoints(layout: RunLayout) -> list[Path]:
    p = layout.baseline("mc_dropout") / "config.json"
    return [p] if p.exists() and layout.predictor_checkpoint().exists() else []


METHOD = Baseline("mc_dropout", train, mc_dropout_runner, entropy_tables("mc_dropout"), _checkpoints,
                  diagnostics=("mc_dropout",), uses_predictor=True, extra={"sigma0_m": SIGMA0})

"""Inference runners: a method's forward pass on a windows batch, the interface every consumer uses.

``runner.fn(batch, slots)`` maps a batch (:func:`satp.engine.batches.gather_batch`)
to the packed outputs of the slots it decodes (``"target"`` or ``"present"``):
``pred_rel`` (N, T_f, 2) positions relative to the last observed one (m), ``idx``
(N,) flat slot b * V + v, and the method's diagnostic(s) (``est``, ``ent``, ``nmap``,
``recon``). The predictor's and the SA module's runners are here; each baseline
brings its own (:mod:`satp.stages.baselines`), and ``load_runner`` there finds any
by name. ``diagnose`` writes their tables; :mod:`satp.eval.bench` times them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

from satp.engine.batches import packed_hist
from satp.engine.frozen import load_predictor, load_sa
from satp.models.base import PredictorOutput, slot_mask
from satp.contracts.graph import fixed_graph, fixed_graph_one
from satp.models.fast import InferencePlan
from satp.models.grip import GripPredictor, count_parameters, fused_seq2seq
from satp.models.sa import SAModule, step_estimates




@dataclass
class Runner:
    """A method's inference: ``fn(batch, slots) -> dict`` (see the module docstring); ``params`` in total."""

    method: str
    params: int
    fn: Callable[[dict, str], dict]
    checkpoints: dict
    #: "plan": the frozen predictor runs through its :class:`~satp.models.fast.InferencePlan` (online path)
    path: str = "eager"


def want_slots(batch: dict, slots: str, dev: torch.device) -> torch.Tensor:
    return batch[slots].to(dev).bool()


def flat_idx(mask: torch.Tensor) -> torch.Tensor:
    return mask.reshape(-1).nonzero(as_tuple=False).squeeze(1)


def predictor_runner(run_dir: str | Path, device: str = "auto", plan: bool = True) -> Runner:
    """The plain stage-1 predictor (trajectories only), through its inference plan where one applies
    (GRIP++; ``plan=False``: the eager modules, for the benchmark; ``runner.path`` says which runs)."""
    adapter, meta = load_predictor(run_dir, device)
    predictor = frozen_predictor(adapter) if plan else adapter

    def fn(batch: dict, slots: str = "target") -> dict:
        with torch.no_grad():
            out = predictor.predict(batch, slots)
            return {"pred_rel": out.pred_rel, "idx": out.idx}

    return Runner("predictor", count_parameters(adapter.model), fn, {"predictor": meta["checkpoint_hash"]},
                  "eager" if predictor is adapter else "plan")


def refuse_hybrid(module: SAModule, variant: str) -> None:
    """A hybrid SA variant (``-resid-gbt``) needs floor_gbt's estimate, which only the batch stages compute
    (:func:`satp.stages.sa.hybrid_floor`): no runner or online method runs it (a ValueError saying so)."""
    if module.cfg.residual:
        raise ValueError(f"SA variant {variant} is a hybrid on {module.cfg.residual} (its input is the floor's "
                         "estimate, computed by the batch stages only): it has no online or benchmark runner")


def sa_runner(run_dir: str | Path, variant: str, device: str = "auto", plan: bool = True) -> Runner:
    """Predictor + self-awareness module (:func:`satp.engine.frozen.load_sa`): ``est`` (N, T_f) is the
    module's per-step error estimate (m, :func:`satp.models.sa.step_estimates`), as its diagnostics hold.
    The frozen pair runs through its inference plan where one applies (the online API's path too);
    ``plan=False``: the eager modules, for the benchmark's comparison."""
    adapter, pmeta = load_predictor(run_dir, device)
    module = load_sa(run_dir, variant, device)
    refuse_hybrid(module, variant)
    label = module.cfg.label
    p = inference_plan(adapter, module) if plan else None

    def fn(batch: dict, slots: str = "target") -> dict:
        with torch.no_grad():
            out, raw = predict_with_sa(adapter, module, batch, slots, p)
            return {"pred_rel": out.pred_rel, "idx": out.idx, "est": step_estimates(raw, label)}

    params = count_parameters(adapter.model) + count_parameters(module)
    return Runner("sa", params, fn, {"predictor": pmeta["checkpoint_hash"]}, "eager" if p is None else "plan")


def _fusable(model, module: SAModule) -> bool:
    """True when the module's graph-feature Seq2Seq has the predictor decoders' shapes (never for a module
    without one: fusion ``full``)."""
    if not isinstance(model, GripPredictor) or module.gf is None:
        return False
    a, b = model.decoders[0], module.gf
    return all(getattr(a.encoder, k) == getattr(b.encoder, k) for k in ("input_size", "hidden_size", "num_layers")) \
        and a.linear.out_features == b.linear.out_features


def inference_plan(adapter, module: SAModule | None = None) -> InferencePlan | None:
    """The frozen predictor's (and SA module's) :class:`~satp.models.fast.InferencePlan`; None where none applies.

    None for a predictor other than GRIP++ and for an SA module whose Seq2Seq does not fuse with it.
    """
    model = getattr(adapter, "model", None)
    if not isinstance(model, GripPredictor) or (module is not None and not _fusable(model, module)):
        return None
    return InferencePlan(model, () if module is None else (module.gf,),
                         () if module is None else ((module.feat_mean, module.feat_std),), module)


def _graph(batch: dict):
    """The fixed-graph function for the plan's path: one sample's from its present agents only (equal)."""
    return fixed_graph_one if batch["present"].shape[0] == 1 else fixed_graph


class PlannedPredictor:
    """A frozen GRIP++ adapter whose ``predict`` runs through its :class:`~satp.models.fast.InferencePlan`.

    Every other attribute is the adapter's. The cache stage predicts through it, and the online
    API does too, so the batch pipeline's trajectories and the online ones are one function
    (equal to float rounding, ``tests/online/test_equality.py``).
    """

    def __init__(self, adapter, plan: InferencePlan):
        self.adapter, self.plan = adapter, plan

    def predict(self, batch: dict, slots: str = "target") -> PredictorOutput:
        return predict_planned(self.adapter, self.plan, batch, slots)

    def __getattr__(self, name: str):
        return getattr(self.adapter, name)


def frozen_predictor(adapter):
    """``adapter`` for frozen inference: a :class:`PlannedPredictor` where a plan applies, else ``adapter``."""
    plan = inference_plan(adapter)
    return adapter if plan is None else PlannedPredictor(adapter, plan)


def predict_planned(adapter, plan: InferencePlan, batch: dict, slots: str = "target") -> PredictorOutput:
    """``adapter.predict(batch, slots)`` of a frozen GRIP++ predictor through its plan (inference)."""
    x, A, _ = adapter.inputs(batch, _graph(batch))
    idx = flat_idx(slot_mask(batch, slots).to(x.device))
    feat = plan.features(x, A, idx)
    disp = plan.decode(feat, GripPredictor.pack(x[:, :2, -1:], idx))[:plan.n_decoders].mean(0)
    return PredictorOutput(disp.cumsum(1), feat, idx)


def predict_with_sa(adapter, module: SAModule, batch: dict, slots: str = "target",
                    plan: InferencePlan | None = None) -> tuple[PredictorOutput, torch.Tensor]:
    """Self-aware inference (no grad): the predictor's trajectories and the module's raw output (N, T_f, D).

    For the GRIP++ predictor the module's graph-feature Seq2Seq runs fused with the
    predictor's three decoders (:func:`satp.models.grip.fused_seq2seq`, one batched
    pass; the two modules "work simultaneously", Fig. 3); the result equals
    ``module(out.feature, out.pred_rel)`` after ``adapter.predict`` (tested). Any
    other predictor runs the two calls one after the other. ``plan``: the frozen pair's
    :class:`~satp.models.fast.InferencePlan` (``InferencePlan(model, (module.gf,))``), the
    same function with less work per frame (online use).
    """
    model = getattr(adapter, "model", None)
    if torch.is_grad_enabled() or not _fusable(model, module):
        out = adapter.predict(batch, slots)
        hist = packed_hist(batch, out.idx) if module.cfg.needs_hist else None
        return out, module(out.feature, out.pred_rel, hist)
    x, A, idx = sa_graph_input(adapter, batch, slots, plan)
    feat = plan.features(x, A, idx) if plan is not None else model.pack(model.encode(x, A), idx)
    outs = sa_decoders(model, module, feat, x, idx, plan)
    pred_rel, raw = sa_estimate(model, module, outs, batch, idx, plan)
    return PredictorOutput(pred_rel, feat, idx), raw


# The pieces of the fused self-aware inference (predict_with_sa), one function each, so that
# benchmarks/roofline.py times exactly the code that runs.
def sa_graph_input(adapter, batch: dict, slots: str, plan: InferencePlan | None = None):
    """-> x (B, 4, T_h, V) float32, A (B, K, V, V) fixed graph, idx (N,) flat slots to decode."""
    x, A, _ = adapter.inputs(batch) if plan is None else adapter.inputs(batch, _graph(batch))
    return x, A, flat_idx(slot_mask(batch, slots).to(x.device))


def sa_decoders(model: GripPredictor, module: SAModule, feat: torch.Tensor, x: torch.Tensor, idx: torch.Tensor,
                plan: InferencePlan | None = None) -> torch.Tensor:
    """The predictor's D decoders and the module's graph-feature Seq2Seq on feat (N, T_h, 64) -> (D + 1, N, T_f, 2)."""
    last = model.pack(x[:, :2, -1:], idx)
    D = len(model.decoders)
    lasts = torch.cat([last.expand(D, *last.shape), last.new_zeros((1, *last.shape))])
    if plan is not None and plan.shared_norms:  # the module's normalisation folded into the plan's weights
        return plan.decode_shared(feat, lasts)
    xs = torch.cat([feat.expand(D, *feat.shape), module.normalise(feat)[None]])
    return (plan.decode(xs, lasts) if plan is not None
            else fused_seq2seq([*model.decoders, module.gf], xs, lasts, model.cfg.future))


def sa_estimate(model: GripPredictor, module: SAModule, outs: torch.Tensor, batch: dict, idx: torch.Tensor,
                plan: InferencePlan | None = None):
    """-> pred_rel (N, T_f, 2) m (mean of the D decoders, cumulated), the module's raw output (N, T_f, D_out).

    One sample (the online frame) with a plan that holds the module's estimator: through the plan (one
    scripted function; ``tests/models/test_fast.py`` holds it to float64); otherwise the module."""
    D = len(model.decoders)
    pred_rel = outs[:D].mean(0).cumsum(1)
    if plan is not None and plan.estimator is not None and batch["present"].shape[0] == 1:
        return pred_rel, plan.estimate(outs[D], pred_rel)
    hist = packed_hist(batch, idx) if module.cfg.needs_hist else None
    return pred_rel, module.estimate(outs[D], pred_rel, hist)

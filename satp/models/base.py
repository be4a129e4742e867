"""A small predictor interface, so the self-awareness module attaches to any predictor.

A *batch* is the dict produced by :class:`satp.engine.batches.WindowsDataset` and
the default collate (or :func:`satp.engine.batches.gather_batch`): features
(B, 4, T_h, V), hist_xy (B, 2, T_h, V), fut_xy (B, 2, T_f, V) (relative metres),
fut_mask (B, T_f, V), present (B, V), target (B, V), origin (B, 2), group,
sample_id (B,).

A :class:`Predictor` maps a batch to a :class:`PredictorOutput` for the slots
it is asked to decode (``"present"`` or ``"target"``), packed in flat slot
order ``idx = b * V + v`` (ascending).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch
from torch import nn

from satp.contracts.graph import fixed_graph
from satp.models.grip import GripPredictor


@dataclass
class PredictorOutput:
    """Packed per-agent outputs.

    pred_rel: (N, T_f, 2) predicted positions relative to each agent's last
        observed position (metres).
    feature: (N, T_h, F) per-agent feature sequence (F = ``feature_dim``).
    idx: (N,) int64 flat slot index b * V + v.
    """

    pred_rel: torch.Tensor
    feature: torch.Tensor
    idx: torch.Tensor


@runtime_checkable
class Predictor(Protocol):
    """Anything with ``feature_dim`` and ``predict(batch, slots) -> PredictorOutput``."""

    feature_dim: int

    def predict(self, batch: dict, slots: str = "target") -> PredictorOutput: ...


@runtime_checkable
class TrajectoryPredictor(Protocol):
    """The small protocol a predictor of your own implements (``[predictors.NAME] source = "module:Class"``).

    ``predict(batch)`` receives a batch of B window samples with V agent slots (T_h = 6
    history and T_f = 6 future steps, 0.5 s apart; positions relative to each sample's
    ``origin``, metres):

    ========== ========================= ====================================================
    key        shape, dtype              meaning
    ========== ========================= ====================================================
    features   (B, 4, T_h, V) float32    dx, dy (m per step), heading (rad), mask (1 = observed)
    hist_xy    (B, 2, T_h, V) float64    history positions (m, relative to origin; 0 unobserved)
    present    (B, V) bool               slot occupied at t0 (the last history step)
    target     (B, V) bool               the agents to predict
    origin     (B, 2) float64            world position of the sample's reference point (m)
    group      (B, V) int64              agent group (``satp.contracts.agents.AGENT_GROUPS``)
    sample_id  (B,) int64                window sample id
    ========== ========================= ====================================================

    (``fut_xy`` and ``fut_mask`` are in the dict too: the truth, never to be used for predicting.)
    It returns the N target agents' trajectories in flat slot order ``b * V + v``
    (ascending, i.e. ``batch["target"].reshape(-1).nonzero()``): a tensor (N, T_f, 2) of
    future positions relative to each agent's last observed position (metres), or a
    tuple (trajectories, features) with per-agent features (N, F) or (N, T_h, F) for the
    self-awareness module, or a :class:`PredictorOutput`. The built-in GRIP++
    (:class:`GripAdapter`) and constant velocity (:class:`satp.models.cv.ConstantVelocity`)
    implement it (their ``predict(batch)`` returns a :class:`PredictorOutput`).
    """

    def predict(self, batch: dict): ...


def as_predictor_output(out, batch: dict, slots: str, future: int, history: int) -> PredictorOutput:
    """What a :class:`TrajectoryPredictor` returned, checked and packed as a :class:`PredictorOutput`.

    Features: (N, F) are repeated over the T_h history steps; none (or F = 0) become one
    all-zero channel (N, T_h, 1). Raises ValueError naming the expected and actual shapes.
    """
    idx = slot_mask(batch, slots).reshape(-1).nonzero(as_tuple=False).squeeze(1)
    feat = None
    if isinstance(out, PredictorOutput):
        pred, feat, idx_out = out.pred_rel, out.feature, out.idx
        if not torch.equal(idx_out.cpu(), idx.cpu()):
            raise ValueError(f"predict(batch): idx of {len(idx_out)} agents; expected the {len(idx)} {slots} slots")
    elif isinstance(out, (tuple, list)):
        if len(out) != 2:
            raise ValueError(f"predict(batch) returned {len(out)} values; expected trajectories [, features]")
        pred, feat = out
    else:
        pred = out
    pred = torch.as_tensor(pred).detach().cpu()
    if tuple(pred.shape) != (len(idx), future, 2):
        raise ValueError(f"predict(batch): trajectories of shape {tuple(pred.shape)}; expected ({len(idx)}, {future}, 2) "
                         f"(N {slots} agents in flat slot order, T_f steps, x/y metres)")
    if not torch.isfinite(pred).all():
        raise ValueError("predict(batch): trajectories hold NaN or inf")
    if feat is None or torch.as_tensor(feat).shape[-1] == 0:
        feat = pred.new_zeros((len(idx), history, 1), dtype=torch.float32)
    feat = torch.as_tensor(feat).detach().cpu().float()
    if feat.dim() == 2:
        feat = feat[:, None, :].expand(-1, history, -1)
    if feat.dim() != 3 or feat.shape[0] != len(idx) or feat.shape[1] != history:
        raise ValueError(f"predict(batch): features of shape {tuple(feat.shape)}; expected ({len(idx)}, F) or "
                         f"({len(idx)}, {history}, F)")
    return PredictorOutput(pred, feat.contiguous(), idx.cpu())


def slot_mask(batch: dict, slots: str) -> torch.Tensor:
    """(B, V) bool: the slots to decode, ``"present"`` (occupied at t0) or ``"target"``."""
    if slots not in ("present", "target"):
        raise ValueError(f"slots must be 'present' or 'target', got {slots!r}")
    return batch[slots].bool()


def last_observed(batch: dict) -> torch.Tensor:
    """(B, 2, V) position at t0 relative to the sample origin (metres); slots present at t0 only."""
    return batch["hist_xy"][:, :, -1, :]


class GripAdapter(nn.Module):
    """:class:`GripPredictor` plus the fixed-graph construction from a windows batch.

    Args:
        model: the GRIP++-style network.
        radius: neighbour radius of the fixed graph (metres), from windows meta.json.
        max_hop: hops of the fixed graph, from windows meta.json.
    """

    def __init__(self, model: GripPredictor, radius: float, max_hop: int):
        super().__init__()
        self.model = model
        self.radius = float(radius)
        self.max_hop = int(max_hop)
        self.feature_dim = model.feature_dim

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def through(self, net: nn.Module) -> "GripAdapter":
        """This adapter with ``net`` running the network: ``self.model`` itself, or a wrapper of it.

        Training under DistributedDataParallel must run the forward pass through
        the wrapper (its gradient all-reduce hooks on that call); ``fit`` hands the
        loss function the wrapper, and the loss calls ``adapter.through(net)``.
        """
        if net is self.model:
            return self
        view = GripAdapter.__new__(GripAdapter)
        nn.Module.__init__(view)
        view.model = net
        view.radius, view.max_hop, view.feature_dim = self.radius, self.max_hop, self.feature_dim
        return view

    def inputs(self, batch: dict, graph=fixed_graph) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> x (B, 4, T_h, V) float32, A (B, K, V, V) fixed graph, present (B, V) bool, on the model's device.

        ``graph``: :func:`~satp.contracts.graph.fixed_graph`, or for one sample its equal
        :func:`~satp.contracts.graph.fixed_graph_one` (built from the present agents only).
        """
        dev = self.device
        x = batch["features"].to(dev, torch.float32, non_blocking=True)
        present = batch["present"].to(dev).bool()
        pos = last_observed(batch).to(dev, torch.float32).transpose(1, 2)  # (B, V, 2)
        A = graph(pos, present, self.radius, self.max_hop)
        return x, A, present

    def predict(self, batch: dict, slots: str = "target", all_slots: bool = False) -> PredictorOutput:
        """Run the network; decode only ``slots`` (packed), or every slot when ``all_slots``.

        With ``all_slots=True`` the decoders run over all B * V slots (GRIP++'s
        own way) and the rows of ``slots`` are selected afterwards; the result
        is the same (tested), only slower.
        """
        x, A, present = self.inputs(batch)
        want = slot_mask(batch, slots).to(x.device)
        if all_slots:
            disp, feat, idx = self.model(x, A, None)
            keep = want.reshape(-1).nonzero(as_tuple=False).squeeze(1)
            disp, feat, idx = disp[keep], feat[keep], idx[keep]
        else:
            disp, feat, idx = self.model(x, A, want)
        return PredictorOutput(disp.cumsum(1), feat, idx)

    def forward(self, batch: dict, slots: str = "target") -> PredictorOutput:
        return self.predict(batch, slots)

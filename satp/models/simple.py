"""A second, graph-free learned predictor, to show the SA module attaches to any predictor.

:class:`GRUPredictor` is a per-agent GRU encoder-decoder (no interaction graph):
the encoder is a 2-layer GRU (hidden ``hidden``) over each agent's history
input (dx, dy (m per step), sin/cos heading, mask: 5 values per step); its
per-step outputs (N, T_h, hidden) are the *feature sequence* given to the SA
module. A GRU decoder (same layers and hidden) starts from the encoder's final
state and the last observed displacement and predicts T_f per-step
displacements (residually, as GRIP++'s Seq2Seq); positions relative to the
last observed position are their cumulative sum (metres).

It implements :class:`satp.models.base.Predictor` (``feature_dim``,
``predict(batch, slots)``), so :func:`satp.stages.cache.cache_predictor` caches it and
:func:`satp.stages.sa.train_sa` trains the SA module on that cache unchanged.
:func:`satp.stages.predictor.train_gru_predictor` trains it with the predictor's loss
(:func:`satp.engine.batches.batch_loss`, mean Euclidean error of the targets).
"""

from __future__ import annotations


import torch
from torch import nn

from satp.models.base import PredictorOutput, slot_mask


class GRUPredictor(nn.Module):
    """Per-agent GRU encoder-decoder. ``predict(batch, slots) -> PredictorOutput``."""

    def __init__(self, hidden: int = 64, layers: int = 2, future: int = 6):
        super().__init__()
        self.feature_dim = hidden
        self.future = int(future)
        self.encoder = nn.GRU(5, hidden, layers, batch_first=True)
        self.decoder = nn.GRU(2, hidden, layers, batch_first=True)
        self.out = nn.Linear(hidden, 2)

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    @staticmethod
    def agent_inputs(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """features (B, 4, T_h, V) -> (N, T_h, 5): dx, dy, sin, cos heading, mask of flat slots ``idx``."""
        B, C, T, V = features.shape
        x = features.permute(0, 3, 2, 1).reshape(B * V, T, C).index_select(0, idx)
        h = x[..., 2:3]
        return torch.cat([x[..., :2], torch.sin(h), torch.cos(h), x[..., 3:4]], dim=-1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (N, T_h, 5) -> (disp (N, T_f, 2) per-step displacements (m), feature (N, T_h, hidden))."""
        feat, h = self.encoder(x)
        inp = x[:, -1:, :2]
        outs = []
        for _ in range(self.future):
            o, h = self.decoder(inp, h)
            inp = self.out(o) + inp
            outs.append(inp)
        return torch.cat(outs, dim=1), feat

    def predict(self, batch: dict, slots: str = "target") -> PredictorOutput:
        feats = batch["features"].to(self.device, torch.float32)
        idx = slot_mask(batch, slots).to(self.device).reshape(-1).nonzero(as_tuple=False).squeeze(1)
        disp, feat = self(self.agent_inputs(feats, idx))
        return PredictorOutput(disp.cumsum(1), feat, idx)



"""The autoencoder (AE) baseline's history decoder (Sec. IV-C-3).

A new decoder on the *frozen* predictor's graph feature reconstructs the
agent's history trajectory; its reconstruction error is the diagnostic.

Decoder: a 2-layer GRU (hidden 60, as GRIP++'s decoders) over the agent's
graph-feature sequence (N, T_h, 64), then a linear layer per step to the 2-D
history position relative to the last observed position (m): output
(N, T_h, 2). The reconstruction error of an agent is the mean Euclidean
distance (m) over its observed history steps (:func:`recon_error`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn


@dataclass
class AEConfig:
    feature_dim: int = 64
    hidden: int = 60
    layers: int = 2

    def to_dict(self) -> dict:
        return asdict(self)


class HistoryDecoder(nn.Module):
    """feature (N, T_h, F) -> reconstructed history positions (N, T_h, 2), metres."""

    def __init__(self, cfg: AEConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or AEConfig()
        self.gru = nn.GRU(cfg.feature_dim, cfg.hidden, cfg.layers, batch_first=True, bidirectional=False)
        self.out = nn.Linear(cfg.hidden, 2)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        o, _ = self.gru(feat)
        return self.out(o)


def recon_error(recon: torch.Tensor, hist: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean Euclidean reconstruction error (m) per agent.

    Args:
        recon, hist: (N, T_h, 2) positions relative to the last observed position (m).
        mask: (N, T_h) history step observed (all observed when None).

    Returns: (N,) mean over observed steps of ||recon - hist||.
    """
    d = torch.linalg.vector_norm(recon - hist, dim=-1)
    if mask is None:
        return d.mean(1)
    m = mask.float()
    return (d * m).sum(1) / m.sum(1).clamp(min=1.0)

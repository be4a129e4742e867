"""The autoencoder (AE) baseline's history decoder (Sec. IV-C-3).

A new decoder on the *frozen* predictor's graph feature reconstructs the
agent's history trajectory; its reconstruction error is the diagnostic.

Decoder: a 2-layer GRU (hidden 104) over the agent's graph-feature sequence
(N, T_h, 64), then a linear layer per step to the 2-D history position
relative to the last observed position (m): output (N, T_h, 2). The
reconstruction error of an agent is the mean Euclidean distance (m) over its
observed history steps (:func:`recon_error`).

Size (Table I: 615,545 parameters with the 496,302-parameter predictor, so a
119,243-parameter decoder): this decoder has 9 H^2 + 206 H + 2 parameters
(GRU layer 0: 3H (64 + H) + 6H, layer 1: 6H^2 + 6H, linear 2H + 2), and
H = 104 gives 118,770, i.e. **615,072** in total, 473 (0.08 %) below the
paper (H = 105: 617,159, 1,614 above; the hidden size 60 of GRIP++'s decoders
gave 44,762 / 541,064). The paper's 119,243 is exactly the self-awareness
module of :mod:`satp.models.sa` with graph-feature-only fusion (``gf``:
Seq2Seq 78,242 + Linear(2, 50) 150 + LSTM 40,800 + Linear(50, 1) 51), which
suggests the authors' AE decoder reused that module's architecture; its
1-value output per step cannot be a 2-D history, so that form is not copied.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn


@dataclass
class AEConfig:
    feature_dim: int = 64
    hidden: int = 104  # Table I's size (module docstring)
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

"""The motion-uncertainty (MU) baseline predictor (Sec. IV-C-1).

GRIP++'s encoder (the graph feature of Fig. 2, unchanged) followed by

* ``K`` maneuver trajectories: the three Seq2Seq GRU decoders of
  :class:`~satp.models.grip.GripPredictor` each decode all ``K`` modes jointly
  (output size 2K per step, residual per mode, starting from the last observed
  displacement); the trajectory of mode k is the decoders' average;
* a maneuver classifier: an MLP on the agent's flattened graph feature
  (T_h x 64 -> 64 -> K logits).

Modes are *learned* (not hand-labelled straight / left / right / stop): the
loss is winner-takes-all, i.e. the masked mean Euclidean position error of the
best mode plus the cross-entropy of the classifier against that winning mode
(:func:`mu_loss`). The prediction whose error the paper measures is the
trajectory of the most probable mode.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch import nn
from torch.nn import functional as F

from satp.models.grip import GripConfig, GripPredictor, Seq2Seq


@dataclass
class MUConfig:
    grip: GripConfig = field(default_factory=GripConfig)
    modes: int = 4
    cls_hidden: int = 64
    history: int = 6  # T_h, the classifier's input length
    ce_weight: float = 1.0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "MUConfig":
        d = dict(d)
        return cls(grip=GripConfig(**d.pop("grip")), **d)


class MUPredictor(GripPredictor):
    """GRIP++ encoder + K mode decoders + maneuver classifier. See the module docstring."""

    def __init__(self, cfg: MUConfig | None = None):
        cfg = cfg or MUConfig()
        super().__init__(cfg.grip)
        self.mu_cfg = cfg
        g = cfg.grip
        K = cfg.modes
        self.decoders = nn.ModuleList(
            [Seq2Seq(g.channels, 2 * K, g.hidden, g.rnn_layers, g.dropout) for _ in range(g.n_decoders)]
        )
        self.classifier = nn.Sequential(
            nn.Flatten(1), nn.Linear(cfg.history * g.channels, cfg.cls_hidden), nn.ReLU(), nn.Linear(cfg.cls_hidden, K)
        )

    def decode_modes(self, feat: torch.Tensor, last: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """feat (N, T_h, 64), last (N, 1, 2) -> disp (N, K, T_f, 2) per-step displacements (m), logits (N, K)."""
        K = self.mu_cfg.modes
        last_k = last.repeat(1, 1, K)
        out = self.decoders[0](feat, last_k, self.cfg.future)
        for dec in self.decoders[1:]:
            out = out + dec(feat, last_k, self.cfg.future)
        out = out / len(self.decoders)  # (N, T_f, 2K)
        N, T, _ = out.shape
        disp = out.view(N, T, K, 2).permute(0, 2, 1, 3)
        return disp, self.classifier(feat)

    def forward_modes(self, x: torch.Tensor, A: torch.Tensor, present: torch.Tensor | None = None):
        """x (B, C, T_h, V), A (B, K_hop, V, V), present (B, V) ->
        disp (N, K, T_f, 2), logits (N, K), feat (N, T_h, 64), idx (N,) flat slot b * V + v."""
        g = self.encode(x, A)
        B, _, _, V = x.shape
        idx = (torch.arange(B * V, device=x.device) if present is None
               else present.reshape(-1).nonzero(as_tuple=False).squeeze(1))
        feat = self.pack(g, idx)
        last = self.pack(x[:, :2, -1:, :], idx)
        disp, logits = self.decode_modes(feat, last)
        return disp, logits, feat, idx

    def forward(self, x: torch.Tensor, A: torch.Tensor, present: torch.Tensor | None = None):
        """Same contract as GripPredictor.forward: disp (N, T_f, 2) of the most probable mode, feat, idx."""
        disp, logits, feat, idx = self.forward_modes(x, A, present)
        best = logits.argmax(1)
        return disp[torch.arange(len(best), device=disp.device), best], feat, idx


def mu_loss(disp: torch.Tensor, logits: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor,
            ce_weight: float = 1.0) -> torch.Tensor:
    """Winner-takes-all loss.

    Args:
        disp: (N, K, T_f, 2) per-step displacements; positions = cumsum over T_f.
        logits: (N, K) classifier logits.
        gt: (N, T_f, 2) true positions relative to the last observed position (m).
        mask: (N, T_f) future step observed.

    Returns: mean over agents of min_k masked-ADE_k + ce_weight * CE(logits, argmin_k).
    """
    pos = disp.cumsum(2)
    m = mask.float()
    d = torch.linalg.vector_norm(pos - gt[:, None], dim=-1)  # (N, K, T_f)
    ade = (d * m[:, None]).sum(-1) / m.sum(-1, keepdim=True).clamp(min=1.0)  # (N, K)
    win = ade.detach().argmin(1)
    keep = m.sum(-1) > 0
    if not bool(keep.any()):
        return disp.sum() * 0.0
    reg = ade.gather(1, win[:, None]).squeeze(1)[keep].mean()
    return reg + ce_weight * F.cross_entropy(logits[keep], win[keep])

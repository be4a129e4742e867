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
:func:`train_gru_predictor` trains it with the predictor's loss
(:func:`satp.engine.batches.batch_loss`, mean Euclidean error of the targets).
"""

from __future__ import annotations

from pathlib import Path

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


def train_gru_predictor(windows_dir: str | Path, out_dir: str | Path, epochs: int = 5, batch_size: int = 32,
                        lr: float = 1e-3, seed: int = 0, hidden: int = 64, device: str = "auto",
                        quiet: bool = False) -> tuple[GRUPredictor, dict]:
    """Train a :class:`GRUPredictor` on the train split (best checkpoint by val ADE, m) in ``out_dir``.

    Returns (the best model in eval mode, fit's result dict).
    """
    from satp.device import resolve
    from satp.engine.batches import batch_loss, evaluate, gather_batch, split_ids
    from satp.engine.training import IndexDataset, TrainConfig, fit, load_checkpoint, seed_everything
    from satp.contracts.window_store import WindowStore

    store = WindowStore(windows_dir)
    dev = resolve(device)
    seed_everything(seed)
    model = GRUPredictor(hidden=hidden, future=int(store.meta["future"])).to(dev)
    tr, va = split_ids(store, "train"), split_ids(store, "val")
    cfg = TrainConfig(epochs=epochs, batch_size=batch_size, lr=lr, seed=seed)
    res = fit(model, IndexDataset(tr), lambda m, ids: batch_loss(m, gather_batch(store, ids)),
              lambda m: {"val_ade": evaluate(m, store, va)["ade"]}, out_dir, cfg, metric="val_ade",
              meta={"hidden": hidden, "future": model.future}, desc="gru predictor", quiet=quiet)
    model.load_state_dict(load_checkpoint(Path(out_dir) / "best.pt", map_location=dev)["model"])
    return model.eval(), res

"""Constant-velocity baseline: the last observed displacement, extrapolated.

For an agent whose last observed per-step displacement (features channels
dx, dy at t0; metres per step at the windows rate, 0 when the step before t0
is unobserved) is d, the prediction at future step k = 1..T_f is ``k * d``
relative to its last observed position (metres).
"""

from __future__ import annotations

import numpy as np
import torch

from satp.models.base import PredictorOutput, slot_mask


def cv_rel(last_disp: np.ndarray, future: int) -> np.ndarray:
    """last_disp (N, 2) metres per step -> (N, T_f, 2) positions relative to the last observed one."""
    k = np.arange(1, future + 1, dtype=np.float64)
    return np.asarray(last_disp, dtype=np.float64)[:, None, :] * k[None, :, None]


class ConstantVelocity:
    """The constant-velocity baseline as a :class:`satp.models.base.Predictor` (no features)."""

    feature_dim = 0

    def __init__(self, future: int = 6):
        self.future = int(future)

    def predict(self, batch: dict, slots: str = "target") -> PredictorOutput:
        x = batch["features"]  # (B, 4, T_h, V)
        B, _, T_h, V = x.shape
        idx = slot_mask(batch, slots).reshape(-1).nonzero(as_tuple=False).squeeze(1)
        last = x[:, :2, -1, :].permute(0, 2, 1).reshape(B * V, 2).index_select(0, idx)  # (N, 2)
        k = torch.arange(1, self.future + 1, dtype=last.dtype, device=last.device)
        pred = last[:, None, :] * k[None, :, None]
        return PredictorOutput(pred, x.new_zeros((len(idx), T_h, 0)), idx)

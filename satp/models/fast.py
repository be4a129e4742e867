"""Inference plan of a frozen :class:`~satp.models.grip.GripPredictor`: the same function, less work.

The online predictor (:mod:`satp.online`) runs the frozen predictor once per
frame (one sample, V = 120 slots, a few dozen of them occupied). Both halves
are mostly arithmetic there, not per-operator overhead: a 22-agent frame is
about 196 MFLOP of matmuls and convolutions (``FlopCounterMode``), and the
stacked decoders took 0.9 ms at 1 agent and 3.6 ms at 22 (2 threads,
2026-12-18). :class:`InferencePlan` is built once from the eval-mode weights and
computes the encoder and decoders exactly as :meth:`GripPredictor.encode` and
:func:`~satp.models.grip.fused_seq2seq` do, up to float rounding
(the online tests hold it to 1e-5 m against the batch pipeline), with:

- BatchNorm folded into the neighbouring convolutions (eval mode: BN is affine).
- Aggregation before the 1x1 graph convolution: ``sum_v (W x_v + b) A[v, w] =
  W (sum_v x_v A[v, w]) + b sum_v A[v, w]``. The first block then aggregates
  4 input channels instead of 3 x 64 output channels.
- The last block computed only at the wanted slots. Every slot feeds every
  other through the learned edge importance, so blocks 1 .. n-1 must run on
  all V slots (an empty slot's feature depends on the present agents). The
  last block's output, though, is read only at the wanted slots; its
  aggregation needs only those columns of the adjacency, and its temporal
  convolution, BatchNorm and residual act per slot. For one sample that skips
  about 5/6 of the last block.
- The decoders' GRU weights stacked once, not per call, a GRU step of 6
  operators instead of 13 (:func:`~satp.models.grip.gru_step_lean`), and the
  step loop compiled by TorchScript.

The plan holds copies of the weights: build it after the weights are final
(frozen models only) and build it again if they change. The frozen predictor's
inference runs through it everywhere (the cache stage, the predictor and SA
runners of the diagnostics stages, the online API), so batch and online numbers
are one function; training, MC dropout, MU, the ensemble and the AE use the
modules themselves, and the benchmarks time both paths.
"""

from __future__ import annotations

import functools
import warnings

import torch
import torch.nn.functional as F
from torch import nn

from satp.models.grip import GripPredictor, GraphConvBlock, fused_seq2seq, seq2seq_loop, stack_seq2seq


@functools.lru_cache(maxsize=1)
def _scripted_loop():
    """:func:`~satp.models.grip.seq2seq_loop` compiled by TorchScript (once per process, ~0.3 s).

    Measured on the smoke run's frames (22 agents, 4 stacked Seq2Seq, 1 thread):
    2.2 ms eager, 1.75 ms scripted, equal outputs. Also tried: ``torch.compile``
    (inductor, ``dynamic=True`` for the varying agent count) was slower than eager
    here (3.4-6.2 ms) and took 7 s to compile; on the encoder it was 1.6x faster
    but 31 s to compile and 3e-5 off eager.
    """
    try:  # TorchScript is deprecated (torch 2.13 warns); where it is gone or fails, the loop runs eagerly
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            return torch.jit.script(seq2seq_loop)
    except Exception:  # noqa: BLE001 - any failure of the optional compiler leaves the same function, uncompiled
        return seq2seq_loop


def _bn_affine(bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    """Eval-mode BatchNorm as y = x * scale + shift: (C,), (C,)."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    return scale, bn.bias - bn.running_mean * scale


class _Block:
    """One :class:`GraphConvBlock` with its BatchNorms folded (eval mode)."""

    def __init__(self, block: GraphConvBlock):
        k = block.gcn.k
        conv = block.gcn.conv
        c_out = conv.out_channels // k
        bn1, conv_t, bn2 = block.tcn[0], block.tcn[2], block.tcn[3]
        s1, t1 = _bn_affine(bn1)
        w = conv.weight.view(k, c_out, -1) * s1[None, :, None]  # (K, C, C_in)
        self.w = w.permute(1, 0, 2).reshape(c_out, -1).contiguous()  # (C, K * C_in), k-major
        self.b = (conv.bias.view(k, c_out) * s1[None, :]).t().contiguous()  # (C, K)
        self.t1 = t1[:, None, None].contiguous()
        s2, t2 = _bn_affine(bn2)
        self.wt = (conv_t.weight * s2[:, None, None, None]).contiguous()
        self.bt = (conv_t.bias * s2 + t2).contiguous()
        self.pad = conv_t.padding
        self.k = k
        if block.residual is None:
            self.res = None
        elif isinstance(block.residual, nn.Identity):
            self.res = "identity"
        else:
            rconv, rbn = block.residual[0], block.residual[1]
            sr, tr = _bn_affine(rbn)
            self.res = ((rconv.weight * sr[:, None, None, None]).contiguous(), (rconv.bias * sr + tr).contiguous())

    def __call__(self, x: torch.Tensor, A: torch.Tensor, cols: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, C_in, T, V), A (B, K, V, V) -> (B, C, T, W): all V slots, or the slots ``cols`` (W = len)."""
        B, c_in, T, V = x.shape
        if cols is not None:
            A = A.index_select(3, cols)
        W = A.shape[-1]
        z = torch.matmul(x.reshape(B, 1, c_in * T, V), A)  # (B, K, C_in * T, W): sum_v x_v A[v, w]
        z = z.view(B, self.k * c_in, T * W)
        y = torch.matmul(self.w, z).view(B, -1, T, W)  # (B, C, T, W)
        y = y + (self.b @ A.sum(2))[:, :, None, :] + self.t1  # conv bias through A, then BN1's shift
        y = F.conv2d(torch.relu_(y), self.wt, self.bt, padding=self.pad)
        if self.res is not None:
            xr = x if cols is None else x.index_select(3, cols)
            y = y + (xr if self.res == "identity" else F.conv2d(xr, *self.res))
        return torch.relu_(y)


class InferencePlan:
    """A frozen predictor's encoder and decoders, precomputed (see the module docstring).

    Args:
        model: the GRIP++-style predictor (its eval-mode weights are copied).
        extra: further :class:`~satp.models.grip.Seq2Seq` modules decoded with the predictor's
            decoders in one fused pass (the SA module's graph-feature Seq2Seq).
    """

    def __init__(self, model: GripPredictor, extra: tuple[nn.Module, ...] = ()):
        with torch.no_grad():
            s0, t0 = _bn_affine(model.input_bn)
            self.s0, self.t0 = s0[None, :, None, None].clone(), t0[None, :, None, None].clone()
            self.blocks = [_Block(b) for b in model.blocks]
            imp = model.edge_importance
            self.importance = None if imp is None else [imp[i + 1].detach().clone() for i in range(len(self.blocks))]
            self.decoders = [*model.decoders, *extra]
            self.weights = stack_seq2seq(self.decoders)
        self.n_decoders = len(model.decoders)
        self.future = model.cfg.future

    @torch.no_grad()
    def features(self, x: torch.Tensor, A: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """x (B, C, T_h, V), A (B, K, V, V), flat slot index idx (N,) -> graph features (N, T_h, 64).

        Equal to ``GripPredictor.pack(model.encode(x, A), idx)`` in eval mode.
        """
        B, _, T, V = x.shape
        x = x * self.s0 + self.t0
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            a = A if self.importance is None else A + self.importance[i]
            if i == last and B == 1:  # only the wanted slots' output is read
                g = block(x, a, idx)
                return g[0].permute(2, 1, 0)  # (N, T, C)
            x = block(x, a)
        return GripPredictor.pack(x, idx)

    @torch.no_grad()
    def decode(self, feat: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
        """:func:`~satp.models.grip.fused_seq2seq` of every decoder (predictor's first) with the stacked weights.

        feat (N, T_h, F) or (D, N, T_h, F), last (N, 1, 2) or (D, N, 1, 2) -> (D, N, T_f, 2).
        """
        return fused_seq2seq(self.decoders, feat, last, self.future, self.weights, lean=True, loop=_scripted_loop())

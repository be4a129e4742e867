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
- Every product of a graph block a plain GEMM on slot-major activations (B, V, T * C), the
  temporal convolution a (T * C, T * C) block-Toeplitz matrix built once (:class:`_Block`).
- The decoders' GRU weights stacked once, not per call, a GRU step of 6
  operators instead of 13 (:func:`~satp.models.grip.gru_step_lean`), and the
  step loop compiled by TorchScript.
- The SA module's estimator (the paper's form: concat fusion, a 2-layer LSTM over T_f steps) as one
  TorchScript function, :func:`lstm_estimate`, for one sample (the online frame): pos_scale and
  out_scale folded into its weights, the LSTM's biases summed and its gates reordered so that one
  sigmoid covers three of them. 17 agents: 0.66x (p10) / 0.58x (p50) of ``SAModule.estimate``'s time
  (2026-12-23, 1 thread, load 8, interleaved; oneDNN's LSTM alone is most of the module's time).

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
from typing import List

import torch
from torch import nn

from satp.models.grip import (GripPredictor, GraphConvBlock, fused_seq2seq, seq2seq_gates_loop, seq2seq_loop,
                              stack_seq2seq)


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
            return torch.jit.script(seq2seq_loop), torch.jit.script(seq2seq_gates_loop), torch.jit.script(lstm_estimate)
    except Exception:  # noqa: BLE001 - any failure of the optional compiler leaves the same function, uncompiled
        return seq2seq_loop, seq2seq_gates_loop, lstm_estimate


def lstm_estimate(g: torch.Tensor, pred: torch.Tensor, w_in: torch.Tensor, b_in: torch.Tensor,
                  layers: List[List[torch.Tensor]], w_out: torch.Tensor, b_out: torch.Tensor) -> torch.Tensor:
    """The paper's SA estimator (:meth:`~satp.models.sa.SAModule.estimate`, fusion concat, LSTM) in one function.

    g (N, T, 2) the processed graph feature, pred (N, T, 2) m -> (N, T, D) =
    ReLU(Linear(LSTM(ReLU(Linear([g, pred / pos_scale]))))) * out_scale, with pos_scale folded into ``w_in``'s
    pred rows and out_scale (> 0) into ``w_out`` / ``b_out``; each LSTM layer ``[w_ih (F, 4W), w_hh (W, 4W),
    b (4W,)]`` with its gate columns reordered i, f, o, g (one sigmoid for three gates) and its two biases summed.
    (Also measured: both layers as one wavefront, T + 1 steps of one (N, 2W) x (2W, 8W) product instead of
    2 T steps: 1.1x this function's time; not kept.)
    """
    N, T, _ = g.shape
    x = torch.relu(torch.addmm(b_in, torch.cat([g, pred], 2).reshape(N * T, -1), w_in))
    for ws in layers:
        w_hh = ws[1]
        W = w_hh.shape[0]
        gx = torch.addmm(ws[2], x, ws[0]).view(N, T, 4 * W)
        h = gx.new_zeros(N, W)
        c = gx.new_zeros(N, W)
        outs: List[torch.Tensor] = []
        for t in range(T):
            gates = gx[:, t] if t == 0 else torch.addmm(gx[:, t], h, w_hh)
            s = torch.sigmoid(gates[:, :3 * W])
            cand = torch.tanh(gates[:, 3 * W:])
            c = s[:, :W] * cand if t == 0 else torch.addcmul(s[:, W:2 * W] * c, s[:, :W], cand)
            h = s[:, 2 * W:] * torch.tanh(c)
            outs.append(h)
        x = torch.stack(outs, 1).reshape(N * T, W)
    return torch.relu(torch.addmm(b_out, x, w_out)).view(N, T, -1)


class _Estimator:
    """An :class:`~satp.models.sa.SAModule`'s estimator weights for :func:`lstm_estimate` (eval mode), or None
    where the module is not the paper's form (fusion concat, LSTM estimator, world frame, no kinematics)."""

    @staticmethod
    def of(module) -> "_Estimator | None":
        cfg = getattr(module, "cfg", None)
        if cfg is None or cfg.full or cfg.fusion != "concat" or cfg.estimator != "lstm" or cfg.needs_hist \
                or cfg.residual:
            return None
        return _Estimator(module)

    def __init__(self, module):
        lin = module.encoder[0]
        w = lin.weight.t().clone()  # (4, W): rows g (2), pred (2)
        w[-2:] /= module.pos_scale
        self.w_in, self.b_in = w.contiguous(), lin.bias.clone()
        lstm = module.temporal.lstm
        W = lstm.hidden_size
        order = torch.cat([torch.arange(0, 2 * W), torch.arange(3 * W, 4 * W), torch.arange(2 * W, 3 * W)])  # i f o g
        self.layers = []
        for k in range(lstm.num_layers):
            w_ih, w_hh = getattr(lstm, f"weight_ih_l{k}")[order], getattr(lstm, f"weight_hh_l{k}")[order]
            b = (getattr(lstm, f"bias_ih_l{k}") + getattr(lstm, f"bias_hh_l{k}"))[order]
            self.layers.append([w_ih.t().contiguous(), w_hh.t().contiguous(), b.contiguous()])
        s = module.out_scale
        self.w_out = (module.decoder.weight.t() * s[None, :]).contiguous()
        self.b_out = (module.decoder.bias * s).contiguous()

    def __call__(self, g: torch.Tensor, pred: torch.Tensor) -> torch.Tensor:
        return _scripted_loop()[2](g, pred.to(g.dtype), self.w_in, self.b_in, self.layers, self.w_out, self.b_out)


def _bn_affine(bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    """Eval-mode BatchNorm as y = x * scale + shift: (C,), (C,)."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    return scale, bn.bias - bn.running_mean * scale


class _Block:
    """One :class:`GraphConvBlock` with its BatchNorms folded (eval mode), on slot-major activations.

    Activations are (B, V, T * C): one row per slot, its T steps' channels side by side, so that every
    product of the block is one plain GEMM and no layout changes between blocks: the aggregation
    (hops stacked, K * V rows), the 1x1 graph convolution ((B * V * T, K * C_in) rows), and the
    temporal convolution as one (T * C, T * C) block-Toeplitz matrix (its zero-padding included).
    """

    def __init__(self, block: GraphConvBlock):
        k = block.gcn.k
        conv = block.gcn.conv
        c_out = conv.out_channels // k
        c_in = conv.in_channels
        bn1, conv_t, bn2 = block.tcn[0], block.tcn[2], block.tcn[3]
        s1, t1 = _bn_affine(bn1)
        w = conv.weight.view(k, c_out, c_in) * s1[None, :, None]  # (K, C, C_in)
        self.w = w.permute(0, 2, 1).reshape(k * c_in, c_out).contiguous()  # (K * C_in, C), rows (k, c_in)
        self.wk = [self.w[i * c_in:(i + 1) * c_in] for i in range(k)]  # (C_in, C) per hop (contiguous views)
        self.b = (conv.bias.view(k, c_out) * s1[None, :]).contiguous()  # (K, C)
        self.t1 = t1.contiguous()
        s2, t2 = _bn_affine(bn2)
        self.wt = (conv_t.weight[..., 0] * s2[:, None, None]).contiguous()  # (C, C, K_t)
        self.bt = (conv_t.bias * s2 + t2).contiguous()
        self.pad = conv_t.padding[0]
        self.k, self.c_in, self.c = k, c_in, c_out
        self._toeplitz: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        if block.residual is None:
            self.res = None
        elif isinstance(block.residual, nn.Identity):
            self.res = "identity"
        else:
            rconv, rbn = block.residual[0], block.residual[1]
            sr, tr = _bn_affine(rbn)
            self.res = ((rconv.weight[:, :, 0, 0] * sr[:, None]).t().contiguous(), (rconv.bias * sr + tr).contiguous())

    def toeplitz(self, T: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The temporal convolution over T steps as (T * C, T * C) weights [(s, c_in), (t, c_out)] and (T * C,) bias."""
        if T not in self._toeplitz:
            C, kt = self.c, self.wt.shape[2]
            big = self.wt.new_zeros(T, C, T, C)
            for t in range(T):
                for s in range(T):
                    j = s - t + self.pad
                    if 0 <= j < kt:
                        big[s, :, t, :] = self.wt[:, :, j].t()
            self._toeplitz[T] = (big.reshape(T * C, T * C).contiguous(), self.bt.repeat(T).contiguous())
        return self._toeplitz[T]

    def __call__(self, x: torch.Tensor, aT: torch.Tensor, T: int, cols: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, V, T * C_in), aT (B, K, V, V) the transposed adjacency (aT[b, k, w, v] = A[b, k, v, w])
        -> (B, W, T * C): all V slots, or the slots ``cols`` (W = len(cols))."""
        B, V, _ = x.shape
        K, c_in, C = self.k, self.c_in, self.c
        if cols is not None:
            aT = aT.index_select(2, cols)
        W = aT.shape[2]
        z = torch.matmul(aT.reshape(B, K * W, V), x)  # (B, K * W, T * C_in): sum_v A[v, w] x_v, every hop
        if B == 1:  # the 1x1 graph convolution hop by hop, each hop's rows (w, t) as they lie: no re-layout
            zk = z.view(K, W * T, c_in)
            y = torch.mm(zk[0], self.wk[0])
            for k in range(1, K):  # out of place: FlopCounterMode counts addmm, not addmm_
                y = torch.addmm(y, zk[k], self.wk[k])
            y = y.view(B, W, T, C)
        else:
            z = z.view(B, K, W, T, c_in).permute(0, 2, 3, 1, 4).reshape(B * W * T, K * c_in)
            y = torch.mm(z, self.w).view(B, W, T, C)  # the 1x1 graph convolution
        bias = torch.matmul(aT.sum(3).transpose(1, 2), self.b) + self.t1  # (B, W, C): conv bias through A, BN1
        y = torch.relu_(y + bias[:, :, None, :]).view(B * W, T * C)
        wt, bt = self.toeplitz(T)
        y = torch.addmm(bt, y, wt).view(B, W, T * C)
        if self.res is not None:
            xr = x if cols is None else x.index_select(1, cols)
            if self.res == "identity":
                y = y + xr
            else:
                y = y + torch.addmm(self.res[1], xr.reshape(B * W * T, c_in), self.res[0]).view(B, W, T * C)
        return torch.relu_(y)


class InferencePlan:
    """A frozen predictor's encoder and decoders, precomputed (see the module docstring).

    Args:
        model: the GRIP++-style predictor (its eval-mode weights are copied).
        extra: further :class:`~satp.models.grip.Seq2Seq` modules decoded with the predictor's
            decoders in one fused pass (the SA module's graph-feature Seq2Seq).
        norms: each extra decoder's input normalisation (mean, std), folded into its first weights.
        sa: the SA module whose estimator :meth:`estimate` runs (:func:`lstm_estimate`; ``estimator`` None
            where the module is not of that form).
    """

    def __init__(self, model: GripPredictor, extra: tuple[nn.Module, ...] = (),
                 norms: tuple[tuple[torch.Tensor, torch.Tensor] | None, ...] = (), sa: nn.Module | None = None):
        with torch.no_grad():
            self.estimator = None if sa is None else _Estimator.of(sa)
            s0, t0 = _bn_affine(model.input_bn)
            self.s0, self.t0 = s0[None, :, None, None].clone(), t0[None, :, None, None].clone()
            self.blocks = [_Block(b) for b in model.blocks]
            imp = model.edge_importance
            self.importance = None if imp is None else [imp[i + 1].detach().transpose(1, 2).contiguous()
                                                        for i in range(len(self.blocks))]
            self.decoders = [*model.decoders, *extra]
            self.weights = stack_seq2seq(self.decoders)
            # every decoder's first input gates from the one shared feature in one (F, D * 3H) product; an extra
            # decoder's input normalisation (x - mean) / std folded into its weights
            w_ih, b_ih = self.weights[0][0][0], self.weights[0][0][2]  # (D, F, 3H), (D, 1, 3H)
            ws, bs = [], []
            for d in range(len(self.decoders)):
                nm = norms[d - len(model.decoders)] if d >= len(model.decoders) and norms else None
                w, b = w_ih[d], b_ih[d, 0]
                if nm is not None:
                    mean, std = nm
                    w = w / std[:, None]
                    b = b - mean @ w
                ws.append(w)
                bs.append(b)
            self.w_shared, self.b_shared = torch.cat(ws, 1).contiguous(), torch.cat(bs).contiguous()
            self.shared_norms = len(norms) == len(extra)
        self.n_decoders = len(model.decoders)
        self.future = model.cfg.future

    @torch.no_grad()
    def features(self, x: torch.Tensor, A: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """x (B, C, T_h, V), A (B, K, V, V), flat slot index idx (N,) -> graph features (N, T_h, 64).

        Equal to ``GripPredictor.pack(model.encode(x, A), idx)`` in eval mode.
        """
        B, C, T, V = x.shape
        h = (x * self.s0 + self.t0).permute(0, 3, 2, 1).reshape(B, V, T * C)  # slot-major (B, V, T * C)
        aT = A.transpose(2, 3)
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            a = aT if self.importance is None else (self.importance[i] + aT)  # contiguous (B, K, V, V)
            if i == last and B == 1:  # only the wanted slots' output is read
                return block(h, a, T, idx).view(len(idx), T, -1)
            h = block(h, a, T)
        return h.reshape(B * V, T, -1).index_select(0, idx)

    @torch.no_grad()
    def decode(self, feat: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
        """:func:`~satp.models.grip.fused_seq2seq` of every decoder (predictor's first) with the stacked weights.

        feat (N, T_h, F) or (D, N, T_h, F), last (N, 1, 2) or (D, N, 1, 2) -> (D, N, T_f, 2).
        """
        return fused_seq2seq(self.decoders, feat, last, self.future, self.weights, lean=True, loop=_scripted_loop()[0])

    @torch.no_grad()
    def estimate(self, g: torch.Tensor, pred: torch.Tensor) -> torch.Tensor:
        """The SA module's ``estimate(g, pred)`` (N, T_f, D) through :func:`lstm_estimate` (``estimator`` set)."""
        return self.estimator(g, pred)

    @torch.no_grad()
    def decode_shared(self, feat: torch.Tensor, lasts: torch.Tensor) -> torch.Tensor:
        """:meth:`decode` of the one feature feat (N, T_h, F) by every decoder (the extra ones' through the
        ``norms`` given at construction), first inputs lasts (D, N, 1, 2) -> (D, N, T_f, 2)."""
        N, T, F = feat.shape
        D = len(self.decoders)
        gi0 = torch.addmm(self.b_shared, feat.reshape(N * T, F), self.w_shared).view(N, T, D, -1).permute(2, 0, 1, 3)
        enc, dec, w_out, b_out = self.weights
        return _scripted_loop()[1](gi0, lasts, enc, dec, w_out, b_out, self.future, True)

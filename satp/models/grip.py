"""The GRIP++-style trajectory predictor (Sec. III-A, III-D; GRIP++, arXiv 1907.07792).

Input: a (B, C, T_h, V) tensor (C = 4 channels: dx, dy, heading, mask; T_h = 6
history steps at 2 Hz; V agent slots) and the fixed graph (B, K, V, V) from
:func:`satp.contracts.graph.fixed_graph` (K = max_hop + 1).

Encoder: BatchNorm2d over the input channels, then three graph convolution
blocks (64 channels, temporal kernel 5, residual connections) with learnable
additive edge importance, as GRIP++. Its (B, 64, T_h, V) output is the *graph
feature* of Fig. 2.

Decoder: three Seq2Seq GRU networks (2-layer encoder and decoder, hidden size
60) over each agent's 64-channel feature sequence, each predicting the T_f
future per-step displacements starting from the last observed displacement;
the prediction is their average. Unlike GRIP++'s own code, the decoders run
over the occupied slots only (a packed index), which gives the same result on
those slots (tested) at a fraction of the cost.

With GRIP++'s published configuration (C=4, V=120, max_hop=2, kernel 5, edge
importance, 3 x 64 channels, 3 GRUs of hidden 60, 2 layers) the model has
exactly 496,302 parameters (Table I, MC-dropout row).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import List

import torch
from torch import nn
from torch.nn import functional as F


@dataclass
class GripConfig:
    in_channels: int = 4
    num_node: int = 120
    max_hop: int = 2
    temporal_kernel: int = 5
    channels: int = 64
    n_blocks: int = 3
    edge_importance: bool = True
    hidden: int = 60
    rnn_layers: int = 2
    n_decoders: int = 3
    dropout: float = 0.5
    graph_dropout: float = 0.0
    future: int = 6

    def to_dict(self) -> dict:
        return asdict(self)


class ConvTemporalGraphical(nn.Module):
    """GRIP++'s graph convolution: a 1x1 convolution to K * C_out channels, then aggregation over
    the K hop matrices: out[:, o, :, w] = sum_k sum_v (W_k x[:, :, :, v] + b_k)[o] A[:, k, v, w].

    Both steps are linear, so when C_in < C_out (the first block: 4 input channels, 64 out)
    the aggregation runs first, on the C_in channels, and the convolution after it (the bias
    times A's column sums): the same function with 16x fewer multiply-adds in the
    aggregation (float rounding differs; ``tests/models/test_grip_order.py``).
    """

    def __init__(self, c_in: int, c_out: int, k: int):
        super().__init__()
        self.k = k
        self.conv = nn.Conv2d(c_in, c_out * k, kernel_size=(1, 1))

    def forward(self, x: torch.Tensor, A: torch.Tensor) -> torch.Tensor:
        """x (B, C_in, T, V), A (B, K, V, V) -> (B, C_out, T, V)."""
        if x.shape[1] < self.conv.out_channels // self.k:
            return self.aggregate_first(x, A)
        return self.conv_first(x, A)

    def conv_first(self, x: torch.Tensor, A: torch.Tensor) -> torch.Tensor:
        """GRIP++'s own order: convolution, then aggregation."""
        x = self.conv(x)
        n, kc, t, v = x.shape
        x = x.view(n, self.k, kc // self.k, t, v)
        return torch.einsum("nkctv,nkvw->nctw", x, A).contiguous()

    def aggregate_first(self, x: torch.Tensor, A: torch.Tensor) -> torch.Tensor:
        """Aggregation over the C_in channels, then the convolution, with weights (C_out, K * C_in)."""
        n, c, t, v = x.shape
        k = self.k
        w = self.conv.weight.view(k, -1, c)  # (K, C_out, C_in)
        co = w.shape[1]
        z = torch.einsum("nctv,nkvw->nkctw", x, A).reshape(n, k * c, t, v)
        out = F.conv2d(z, w.permute(1, 0, 2).reshape(co, k * c, 1, 1))
        bias = torch.einsum("ko,nkw->now", self.conv.bias.view(k, co), A.sum(2))  # b_k times column sums
        return out + bias[:, :, None, :]


class GraphConvBlock(nn.Module):
    """GRIP++ graph operation layer: graph conv, BN, ReLU, temporal conv, BN, dropout, residual."""

    def __init__(self, c_in: int, c_out: int, k: int, t_kernel: int, dropout: float = 0.0, residual: bool = True):
        super().__init__()
        pad = ((t_kernel - 1) // 2, 0)
        self.gcn = ConvTemporalGraphical(c_in, c_out, k)
        self.tcn = nn.Sequential(
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
            nn.Conv2d(c_out, c_out, (t_kernel, 1), (1, 1), pad),
            nn.BatchNorm2d(c_out),
            nn.Dropout(dropout, inplace=True),
        )
        if not residual:
            self.residual = None
        elif c_in == c_out:
            self.residual = nn.Identity()
        else:
            self.residual = nn.Sequential(nn.Conv2d(c_in, c_out, kernel_size=1), nn.BatchNorm2d(c_out))
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor, A: torch.Tensor) -> torch.Tensor:
        res = 0 if self.residual is None else self.residual(x)
        return self.relu(self.tcn(self.gcn(x, A)) + res)


class Seq2Seq(nn.Module):
    """GRIP++'s GRU Seq2Seq: encode a feature sequence, decode T_f residual steps of size 2."""

    def __init__(self, in_size: int, out_size: int = 2, hidden: int = 60, layers: int = 2, dropout: float = 0.5):
        super().__init__()
        self.encoder = nn.GRU(in_size, hidden, layers, batch_first=True)
        self.decoder = nn.GRU(out_size, hidden, layers, batch_first=True)
        self.dropout = nn.Dropout(dropout)
        self.linear = nn.Linear(hidden, out_size)

    def forward(self, seq: torch.Tensor, last: torch.Tensor, steps: int) -> torch.Tensor:
        """seq (N, T_h, F), last (N, 1, 2) -> (N, steps, 2)."""
        _, h = self.encoder(seq)
        inp = last
        outs = []
        for _ in range(steps):
            o, h = self.decoder(inp, h)
            inp = self.linear(self.dropout(o)) + inp
            outs.append(inp)
        return torch.cat(outs, dim=1)


class GripPredictor(nn.Module):
    """GRIP++-style predictor. See the module docstring for shapes and the parameter count."""

    feature_dim = 64

    def __init__(self, cfg: GripConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or GripConfig()
        k = cfg.max_hop + 1
        self.feature_dim = cfg.channels
        self.input_bn = nn.BatchNorm2d(cfg.in_channels)
        blocks = [GraphConvBlock(cfg.in_channels, cfg.channels, k, cfg.temporal_kernel, cfg.graph_dropout)]
        blocks += [GraphConvBlock(cfg.channels, cfg.channels, k, cfg.temporal_kernel, cfg.graph_dropout)
                   for _ in range(cfg.n_blocks - 1)]
        self.blocks = nn.ModuleList(blocks)
        # GRIP++ keeps one importance tensor per entry of its layer list, the input BN included.
        n_imp = cfg.n_blocks + 1
        if cfg.edge_importance:
            self.edge_importance = nn.ParameterList(
                [nn.Parameter(torch.ones(k, cfg.num_node, cfg.num_node)) for _ in range(n_imp)]
            )
        else:
            self.edge_importance = None
        self.decoders = nn.ModuleList(
            [Seq2Seq(cfg.channels, 2, cfg.hidden, cfg.rnn_layers, cfg.dropout) for _ in range(cfg.n_decoders)]
        )

    # -- encoder -------------------------------------------------------------------------
    def encode(self, x: torch.Tensor, A: torch.Tensor) -> torch.Tensor:
        """x (B, C, T_h, V), A (B, K, V, V) -> graph feature (B, 64, T_h, V)."""
        x = self.input_bn(x)
        for i, block in enumerate(self.blocks):
            a = A if self.edge_importance is None else A + self.edge_importance[i + 1]
            x = block(x, a)
        return x

    # -- decoder -------------------------------------------------------------------------
    @staticmethod
    def pack(t: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """(B, C, T, V) -> (N, T, C) rows of the flat slot index ``idx`` (b * V + v)."""
        B, C, T, V = t.shape
        return t.permute(0, 3, 2, 1).reshape(B * V, T, C).index_select(0, idx)

    def decode_packed(self, feat: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
        """feat (N, T_h, 64), last (N, 1, 2) -> per-step displacements (N, T_f, 2), mean of the decoders.

        In inference (no grad, no active dropout) the decoders run fused
        (:func:`fused_seq2seq`: the same GRU equations, all decoders at once with
        batched matmuls), which gives the module-by-module result to float
        rounding at a fraction of the per-call overhead; training and MC-dropout
        sampling use the modules themselves.
        """
        if not torch.is_grad_enabled() and not any(d.dropout.training for d in self.decoders):
            return fused_seq2seq(self.decoders, feat, last, self.cfg.future).mean(0)
        out = self.decoders[0](feat, last, self.cfg.future)
        for dec in self.decoders[1:]:
            out = out + dec(feat, last, self.cfg.future)
        return out / len(self.decoders)

    def forward(self, x: torch.Tensor, A: torch.Tensor, present: torch.Tensor | None = None):
        """Predict per-step future displacements.

        Args:
            x: (B, C, T_h, V) input; channels 0, 1 are per-step displacements (m).
            A: (B, K, V, V) fixed graph.
            present: (B, V) bool slots to decode; all slots when None.

        Returns:
            disp (N, T_f, 2) per-step displacements (m) of the packed slots,
            feat (N, T_h, 64) their graph features, idx (N,) flat slot indices b * V + v.
        """
        g = self.encode(x, A)
        B, _, _, V = x.shape
        if present is None:
            idx = torch.arange(B * V, device=x.device)
        else:
            idx = present.reshape(-1).nonzero(as_tuple=False).squeeze(1)
        feat = self.pack(g, idx)
        last = self.pack(x[:, :2, -1:, :], idx)  # (N, 1, 2)
        return self.decode_packed(feat, last), feat, idx


def _stack_gru(grus: list[nn.GRU], layer: int):
    """Per-decoder GRU weights of one layer, stacked for bmm: (D, in, 3H), (D, H, 3H), (D, 1, 3H) x 2."""
    w_ih = torch.stack([getattr(g, f"weight_ih_l{layer}").t() for g in grus])
    w_hh = torch.stack([getattr(g, f"weight_hh_l{layer}").t() for g in grus])
    b_ih = torch.stack([getattr(g, f"bias_ih_l{layer}") for g in grus])[:, None, :]
    b_hh = torch.stack([getattr(g, f"bias_hh_l{layer}") for g in grus])[:, None, :]
    return [w_ih, w_hh, b_ih, b_hh]


def _gru_step(gi: torch.Tensor, h: torch.Tensor, w_hh: torch.Tensor, b_hh: torch.Tensor) -> torch.Tensor:
    """One GRU step for D stacked cells: gi (D, N, 3H) input gates (bias included), h (D, N, H)."""
    gh = torch.baddbmm(b_hh, h, w_hh)
    i_r, i_z, i_n = gi.chunk(3, dim=-1)
    h_r, h_z, h_n = gh.chunk(3, dim=-1)
    r = torch.sigmoid(i_r + h_r)
    z = torch.sigmoid(i_z + h_z)
    n = torch.tanh(i_n + r * h_n)
    return n + z * (h - n)


def stack_seq2seq(decoders) -> tuple:
    """The weights :func:`fused_seq2seq` runs D same-shaped :class:`Seq2Seq` modules with, stacked once.

    Returns (encoder layers, decoder layers, output weight (D, H, 2), output bias (D, 1, 2)); each layer
    as :func:`_stack_gru` gives it.
    """
    layers = decoders[0].encoder.num_layers
    enc = [_stack_gru([d.encoder for d in decoders], k) for k in range(layers)]
    dec = [_stack_gru([d.decoder for d in decoders], k) for k in range(layers)]
    w_out = torch.stack([d.linear.weight.t() for d in decoders])
    b_out = torch.stack([d.linear.bias for d in decoders])[:, None, :]
    return enc, dec, w_out, b_out


def gru_step_lean(gi: torch.Tensor, h: torch.Tensor, w_hh: torch.Tensor, b_hh: torch.Tensor) -> torch.Tensor:
    """:func:`_gru_step` in 6 operators instead of 13 (r and z in one sigmoid, addcmul, lerp).

    The same equations; float rounding differs (lerp), so the batch pipeline keeps
    :func:`_gru_step` and the per-frame inference plan (:mod:`satp.models.fast`) uses this.
    """
    H = h.shape[-1]
    gh = torch.baddbmm(b_hh, h, w_hh)
    rz = torch.sigmoid(gi[..., :2 * H] + gh[..., :2 * H])
    n = torch.tanh(torch.addcmul(gi[..., 2 * H:], rz[..., :H], gh[..., 2 * H:]))
    return torch.lerp(n, h, rz[..., H:])


def fused_seq2seq(decoders, feat: torch.Tensor, last: torch.Tensor, steps: int, weights: tuple | None = None,
                  lean: bool = False, loop=None) -> torch.Tensor:
    """Run D same-shaped :class:`Seq2Seq` modules at once (inference) with batched matmuls.

    Args:
        feat: (N, T_h, F) shared by all, or (D, N, T_h, F) one input per module.
        last: (N, 1, 2) or (D, N, 1, 2): each module's first decoder input.
        weights: :func:`stack_seq2seq` of ``decoders``, when already stacked (frozen modules).
        lean: the GRU step :func:`gru_step_lean` instead of :func:`_gru_step`.
        loop: :func:`seq2seq_loop` (default) or a compiled form of it.

    Returns: (D, N, steps, 2), module d's output at [d] (equal to ``decoders[d](...)``).
    """
    D = len(decoders)
    N, T, F = feat.shape[-3:]
    enc, dec, w_out, b_out = weights if weights is not None else stack_seq2seq(decoders)
    return (loop or seq2seq_loop)(feat.expand(D, N, T, F), last.expand(D, N, 1, last.shape[-1]), enc, dec, w_out,
                                  b_out, steps, lean)


def seq2seq_loop(x: torch.Tensor, last: torch.Tensor, enc: List[List[torch.Tensor]], dec: List[List[torch.Tensor]],
                 w_out: torch.Tensor, b_out: torch.Tensor, steps: int, lean: bool) -> torch.Tensor:
    """The loop of :func:`fused_seq2seq`: x (D, N, T_h, F), last (D, N, 1, 2), stacked weights -> (D, N, steps, 2).

    Plain tensors and lists only, so that ``torch.jit.script`` compiles this very
    function (:mod:`satp.models.fast` runs it scripted: the same operations, less
    interpreter overhead per step).
    """
    D, N, T, F = x.shape
    gi0 = torch.baddbmm(enc[0][2], x.reshape(D, N * T, F), enc[0][0]).view(D, N, T, -1)
    return seq2seq_gates_loop(gi0, last, enc, dec, w_out, b_out, steps, lean)


def seq2seq_gates_loop(gi0: torch.Tensor, last: torch.Tensor, enc: List[List[torch.Tensor]],
                       dec: List[List[torch.Tensor]], w_out: torch.Tensor, b_out: torch.Tensor, steps: int,
                       lean: bool) -> torch.Tensor:
    """:func:`seq2seq_loop` from the first encoder layer's input gates gi0 (D, N, T_h, 3H) (bias included; any
    strides) on: the inference plan computes them for every decoder in one product."""
    D, N, T, _ = gi0.shape
    H = enc[0][1].shape[1]
    h: List[torch.Tensor] = []
    xs = gi0
    for k, ws in enumerate(enc):
        gi = gi0 if k == 0 else torch.baddbmm(ws[2], xs, ws[0]).view(D, N, T, -1)
        hk = gi0.new_zeros(D, N, H)
        outs: List[torch.Tensor] = []
        for t in range(T):
            hk = gru_step_lean(gi[:, :, t], hk, ws[1], ws[3]) if lean else _gru_step(gi[:, :, t], hk, ws[1], ws[3])
            outs.append(hk)
        h.append(hk)
        xs = torch.stack(outs, dim=2).reshape(D, N * T, H)
    inp = last[:, :, 0]
    preds: List[torch.Tensor] = []
    for _ in range(steps):
        y = inp
        for k in range(len(dec)):
            ws = dec[k]
            gi = torch.baddbmm(ws[2], y, ws[0])
            h[k] = gru_step_lean(gi, h[k], ws[1], ws[3]) if lean else _gru_step(gi, h[k], ws[1], ws[3])
            y = h[k]
        inp = torch.baddbmm(b_out, y, w_out) + inp
        preds.append(inp)
    return torch.stack(preds, dim=2)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())

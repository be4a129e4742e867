"""Independent reference transcriptions for the reference-output tests.

Everything here is written out from the equations (PyTorch's documented GRU /
LSTM / Conv1d equations, the paper's Sec. III-B and the docstrings of the
modules under test) with plain tensor arithmetic in float64; no ``nn`` module,
no ``torch.nn.functional`` layer and no satp function is called. The tests feed
these functions the weights of a seeded tiny satp module (``state_dict``) and
compare with the module's own output, so a change to the fusion order, an
activation, a scale or a label form in satp shows up as a mismatch.
"""

from __future__ import annotations

import math

import numpy as np
import torch

Tensor = torch.Tensor


def _d(t: Tensor) -> Tensor:
    return t.detach().double()


def linear(x: Tensor, w: Tensor, b: Tensor | None) -> Tensor:
    """y = x W^T + b over the last axis."""
    y = x @ _d(w).T
    return y if b is None else y + _d(b)


def relu(x: Tensor) -> Tensor:
    return torch.where(x > 0, x, torch.zeros_like(x))


def sigmoid(x: Tensor) -> Tensor:
    return 1.0 / (1.0 + torch.exp(-x))


def tanh(x: Tensor) -> Tensor:
    e = torch.exp(-2.0 * x)
    return (1.0 - e) / (1.0 + e)


# -- recurrent layers (PyTorch's equations, gate order r, z, n for GRU; i, f, g, o for LSTM) --------
def gru_cell(x: Tensor, h: Tensor, sd: dict, pre: str, k: int) -> Tensor:
    """h' of one GRU layer ``k``: r = s(W_ir x + b_ir + W_hr h + b_hr), z likewise,
    n = tanh(W_in x + b_in + r (W_hn h + b_hn)), h' = (1 - z) n + z h."""
    gi = linear(x, sd[f"{pre}weight_ih_l{k}"], sd[f"{pre}bias_ih_l{k}"])
    gh = linear(h, sd[f"{pre}weight_hh_l{k}"], sd[f"{pre}bias_hh_l{k}"])
    H = h.shape[-1]
    r = sigmoid(gi[..., :H] + gh[..., :H])
    z = sigmoid(gi[..., H:2 * H] + gh[..., H:2 * H])
    n = tanh(gi[..., 2 * H:] + r * gh[..., 2 * H:])
    return (1.0 - z) * n + z * h


def gru(seq: Tensor, sd: dict, pre: str, layers: int, hidden: int, h0: list[Tensor] | None = None):
    """Stacked GRU over seq (N, T, C) -> (outputs of the top layer (N, T, H), [h_T per layer])."""
    N, T, _ = seq.shape
    h = [seq.new_zeros(N, hidden) for _ in range(layers)] if h0 is None else list(h0)
    outs = []
    for t in range(T):
        x = seq[:, t]
        for k in range(layers):
            h[k] = gru_cell(x, h[k], sd, pre, k)
            x = h[k]
        outs.append(x)
    return torch.stack(outs, 1), h


def lstm(seq: Tensor, sd: dict, pre: str, layers: int, hidden: int) -> Tensor:
    """Stacked LSTM, zero initial state: i, f, o = s(.), g = tanh(.), c' = f c + i g, h' = o tanh(c')."""
    N, T, _ = seq.shape
    h = [seq.new_zeros(N, hidden) for _ in range(layers)]
    c = [seq.new_zeros(N, hidden) for _ in range(layers)]
    H = hidden
    outs = []
    for t in range(T):
        x = seq[:, t]
        for k in range(layers):
            g = linear(x, sd[f"{pre}weight_ih_l{k}"], sd[f"{pre}bias_ih_l{k}"]) + \
                linear(h[k], sd[f"{pre}weight_hh_l{k}"], sd[f"{pre}bias_hh_l{k}"])
            i, f, gg, o = sigmoid(g[..., :H]), sigmoid(g[..., H:2 * H]), tanh(g[..., 2 * H:3 * H]), sigmoid(g[..., 3 * H:])
            c[k] = f * c[k] + i * gg
            h[k] = o * tanh(c[k])
            x = h[k]
        outs.append(x)
    return torch.stack(outs, 1)


def conv_same(seq: Tensor, w: Tensor, b: Tensor) -> Tensor:
    """1-D cross-correlation over the steps of seq (N, T, C_in), zero padding K // 2 each side.

    w (C_out, C_in, K): y[n, t, o] = b[o] + sum_{c, j} w[o, c, j] x[n, t + j - K // 2, c].
    """
    N, T, C = seq.shape
    K = w.shape[-1]
    pad = K // 2
    xp = torch.cat([seq.new_zeros(N, pad, C), seq, seq.new_zeros(N, pad, C)], 1)
    y = seq.new_zeros(N, T, w.shape[0]) + _d(b)
    wd = _d(w)
    for j in range(K):
        y = y + xp[:, j:j + T] @ wd[:, :, j].T
    return y


def seq2seq(seq: Tensor, last: Tensor, steps: int, sd: dict, pre: str, layers: int, hidden: int) -> Tensor:
    """GRIP++'s Seq2Seq: encode seq, then ``steps`` times: o = decoder GRU(inp), inp = Linear(o) + inp."""
    _, h = gru(seq, sd, pre + "encoder.", layers, hidden)
    inp = last
    outs = []
    for _ in range(steps):
        x = inp
        for k in range(layers):
            h[k] = gru_cell(x, h[k], sd, pre + "decoder.", k)
            x = h[k]
        inp = linear(x, sd[pre + "linear.weight"], sd[pre + "linear.bias"]) + inp
        outs.append(inp)
    return torch.stack(outs, 1)


# -- the self-awareness module (Sec. III-B, Fig. 2) ---------------------------------------------------
def sa_forward(module, feature: Tensor, pred: Tensor, pre_relu: bool = False) -> Tensor:
    """The module's output (N, T_f, D) from its weights and buffers, written out step by step.

    1. graph feature processing: x = (feature - mean) / std; Seq2Seq, first decoder input 0;
    2. fusion: concat [processed feature, pred / pos_scale] | add | gf (processed feature only);
    3. error estimation: encoder Linear + ReLU, then 2-layer LSTM | 2 x (Linear + ReLU) |
       2 x (Conv1d k=3 + ReLU); decoder Linear; ``none``: one Linear;
    4. output: ReLU, times out_scale (``pre_relu``: the decoder's output before both).
    """
    cfg = module.cfg
    sd = {k: v.detach().double() for k, v in module.state_dict().items()}
    x = (_d(feature) - sd["feat_mean"]) / sd["feat_std"]
    N = x.shape[0]
    g = seq2seq(x, x.new_zeros(N, 2), cfg.future, sd, "gf.", cfg.gf_layers, cfg.gf_hidden)
    p = _d(pred) / sd["pos_scale"]
    if cfg.fusion == "concat":
        fused = torch.cat([g, p], -1)
    elif cfg.fusion == "add":
        fused = g + p
    else:
        fused = g
    if cfg.estimator == "none":
        out = linear(fused, sd["decoder.weight"], sd["decoder.bias"])
    else:
        e = relu(linear(fused, sd["encoder.0.weight"], sd["encoder.0.bias"]))
        if cfg.estimator == "lstm":
            h = lstm(e, sd, "temporal.lstm.", cfg.layers, cfg.hidden)
        elif cfg.estimator == "mlp":
            h = e
            for k in range(cfg.layers):
                h = relu(linear(h, sd[f"temporal.net.{2 * k}.weight"], sd[f"temporal.net.{2 * k}.bias"]))
        else:
            h = e
            for k in range(cfg.layers):
                h = relu(conv_same(h, sd[f"temporal.net.{2 * k}.weight"], sd[f"temporal.net.{2 * k}.bias"]))
        out = linear(h, sd["decoder.weight"], sd["decoder.bias"])
    return out if pre_relu else relu(out) * sd["out_scale"]


def step_estimate(out: np.ndarray, label: str) -> np.ndarray:
    """Per-step Euclidean error estimate (N, T) from a module output (N, T, D), by loops.

    distance: the value itself; position: sqrt(ex^2 + ey^2); velocity: the position error
    rebuilt as the running sum of the per-step (|dvx|, |dvy|), then its norm.
    """
    N, T, _ = out.shape
    est = np.zeros((N, T))
    for n in range(N):
        acc = [0.0, 0.0]
        for t in range(T):
            if label == "distance":
                est[n, t] = out[n, t, 0]
            elif label == "position":
                est[n, t] = math.hypot(out[n, t, 0], out[n, t, 1])
            else:
                acc = [acc[0] + out[n, t, 0], acc[1] + out[n, t, 1]]
                est[n, t] = math.hypot(*acc)
    return est


def label_ref(pred: np.ndarray, gt: np.ndarray, label: str) -> np.ndarray:
    """Training label (N, T, D) by loops: distance ||s - s^|| (Eq. 1); position (|dx|, |dy|);
    velocity |(p^_t - p^_{t-1}) - (p_t - p_{t-1})| per axis with p_0 = 0."""
    N, T, _ = pred.shape
    out = np.zeros((N, T, 1 if label == "distance" else 2))
    for n in range(N):
        for t in range(T):
            dx, dy = pred[n, t] - gt[n, t]
            if label == "distance":
                out[n, t, 0] = math.hypot(dx, dy)
            elif label == "position":
                out[n, t] = abs(dx), abs(dy)
            else:
                pp = pred[n, t - 1] if t else np.zeros(2)
                gp = gt[n, t - 1] if t else np.zeros(2)
                out[n, t] = np.abs((pred[n, t] - pp) - (gt[n, t] - gp))
    return out


# -- baselines -------------------------------------------------------------------------------------
def entropy_ref(pos: np.ndarray, weights: np.ndarray | None = None, sigma0: float = 0.1) -> np.ndarray:
    """H_t = 0.5 log det(I + Sigma_t / sigma0^2) of the S (weighted) positions, by loops over agents and steps.

    pos (N, S, T, 2); weights (N, S) (normalised here); the determinant by numpy.
    """
    N, S, T, _ = pos.shape
    H = np.zeros((N, T))
    for n in range(N):
        w = np.full(S, 1.0 / S) if weights is None else np.asarray(weights[n], float) / np.sum(weights[n])
        for t in range(T):
            p = pos[n, :, t].astype(float)  # (S, 2)
            mu = (w[:, None] * p).sum(0)
            cov = sum(w[s] * np.outer(p[s] - mu, p[s] - mu) for s in range(S))
            H[n, t] = 0.5 * math.log(np.linalg.det(np.eye(2) + cov / sigma0**2))
    return H


def maneuver_ref(heading0: np.ndarray, fut: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """MU's maneuver label (N,) by loops, from the rules documented in :mod:`satp.models.mu`.

    heading0 (N,) rad; fut (N, T, 2) positions relative to t0; mask (N, T) observed. Classes 0 straight,
    1 left, 2 right, 3 U-turn or stationary, -1 no observed future. The points are t0 (origin) and the
    observed future positions in order; L = the last one's step. Stationary when the polyline through
    them is shorter than 1.5 m x L / T. Otherwise delta = the direction from the latest earlier point at
    least 0.5 m from p_L (the origin when none) to p_L, minus heading0, wrapped to [-180, 180) degrees:
    |delta| >= 150 U-turn, delta >= 30 left, delta <= -30 right, else straight.
    """
    N, T, _ = fut.shape
    out = np.full(N, -1, dtype=np.int64)
    for n in range(N):
        pts = [(0, (0.0, 0.0))] + [(j + 1, (float(fut[n, j, 0]), float(fut[n, j, 1]))) for j in range(T) if mask[n, j]]
        if len(pts) == 1:
            continue
        L, pL = pts[-1]
        path = sum(math.dist(pts[i][1], pts[i - 1][1]) for i in range(1, len(pts)))
        if path < 1.5 * L / T:
            out[n] = 3
            continue
        start = (0.0, 0.0)
        for _, p in reversed(pts[:-1]):
            if math.dist(p, pL) >= 0.5:
                start = p
                break
        psi = math.atan2(pL[1] - start[1], pL[0] - start[0])
        delta = (math.degrees(psi - float(heading0[n])) + 180.0) % 360.0 - 180.0
        out[n] = 3 if abs(delta) >= 150.0 else 1 if delta >= 30.0 else 2 if delta <= -30.0 else 0
    return out

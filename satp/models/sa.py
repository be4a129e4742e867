"""The self-awareness (SA) module (Sec. III-B, III-D; Fig. 2) and its ablation variants.

Inputs, per target agent (N agents, T_h = 6 history and T_f = 6 future steps at 2 Hz):

* ``feature`` (N, T_h, F): the predictor's graph feature (F = 64 for GRIP++),
  time-major, as in the stage-1 cache;
* ``pred`` (N, T_f, 2): the predicted positions relative to the agent's last
  observed position (metres).

Submodules:

1. *Graph-feature processing*: a Seq2Seq network (GRIP++'s, :class:`satp.models.grip.Seq2Seq`):
   2-layer GRU encoder (hidden 60) over the normalised feature, 2-layer GRU
   decoder whose first input is 0, a linear layer per step to 2 values, each
   step's output fed back (residually) as the next input -> (N, T_f, 2), the
   predicted trajectory's size.
2. *Fusion* (``fusion``): ``concat`` (the paper's: [processed feature, pred]
   per step -> 4 values), ``add`` (processed feature + pred -> 2) or ``gf``
   (processed feature only -> 2). ``pred`` enters divided by ``pos_scale``.
3. *Error estimation* (``estimator``): ``lstm`` (the paper's: per-step MLP
   encoder Linear(C, 50) + ReLU, 2-layer LSTM (hidden 50) over the T_f steps,
   per-step MLP decoder Linear(50, D)); ``mlp`` (the LSTM replaced by two
   per-step Linear(50, 50) + ReLU layers, no mixing across steps); ``conv``
   (the LSTM replaced by two Conv1d(50, 50, kernel 3, padding 1) + ReLU over
   the steps); ``none`` (no estimation submodule: Linear(C, D) per step). A
   ReLU ends every variant, so estimates are non-negative; the output is
   multiplied by the buffer ``out_scale`` (metres, the training labels' mean).
   The decoder bias starts at 1 (est = out_scale), so the ReLU is not dead at
   initialisation.

Output forms (``label``), D values per step, metres:

* ``distance`` (D = 1, the paper's): z_t = ||s_t - s^_t|| (Eq. 1).
* ``position`` (D = 2): (|dx_t|, |dy_t|) of the position error.
* ``velocity`` (D = 2): (|dvx_t|, |dvy_t|), dv_t = (p^_t - p^_{t-1}) - (p_t - p_{t-1}),
  p_0 = 0 (the last observed position) - the per-step displacement error.

:func:`step_estimates` turns an output into a per-step Euclidean error estimate
est_t (metres): distance: the output itself; position: sqrt(ex^2 + ey^2);
velocity: the position error reconstructed as the cumulative sum of the
per-step velocity errors per axis (an upper bound of |position error| by the
triangle inequality), then sqrt(ex^2 + ey^2). The diagnostics against ADE and
FDE (Sec. IV-B) are score_ade = mean_t est_t and score_fde = est_{T_f}.

Normalisation buffers (not parameters, fitted on the stage-2 training rows by
:meth:`SAModule.fit_normalisation`): per-channel feature mean/std, a scalar
``pos_scale`` (RMS of pred, m) and ``out_scale`` (mean label per output value, m).

Variants beyond the paper (``SAConfig.frame`` / ``kinematics``; the paper's
configuration stays the reference row):

* ``frame="agent"``: the predicted trajectory (and the history, below) enter
  rotated into the agent's heading frame, the x axis along its last observed
  displacement (from ``hist``; when it moved less than :data:`MIN_MOVE` m in
  the last step, the direction of its whole history; when that is also
  shorter, no rotation). Roads that point in different directions in two
  scenes then look alike to the module. Only with ``label="distance"``, which
  is rotation invariant.
* ``kinematics=True``: the agent's own history positions ``hist`` (N, T_h, 2,
  relative to the last observed position, divided by ``pos_scale``),
  flattened, are concatenated to the fused input of every future step (2 T_h
  more inputs to the error estimator's encoder).

Both need ``hist`` in :meth:`SAModule.forward` (the stage-1 cache holds it).

The module that uses what it is given (``fusion="full"``, variant
``full-mlp-distance-agent-kin``; issue 29): the paper squeezes the 64-d graph
feature through a Seq2Seq to 2 values per step before it meets the
prediction. ``full`` has no Seq2Seq: one vector per agent (:func:`full_inputs`)
of

* the whole normalised graph feature at the agent's slot, (T_h, F) flattened;
* the history and the prediction in the agent's heading frame, divided by ``pos_scale``;
* the agent's kinematics from them: step lengths (m per step: speed), their
  differences (acceleration) and the turning angle at every step (rad), of
  the history and of the prediction, and the predicted path length,

standardised with buffers fitted on the training rows (``rich_mean`` /
``rich_std``; the graph part is already standardised), goes through an MLP
(``rich_layers`` Linear(., ``rich_hidden``) + ReLU layers, then Linear(., T_f D)),
a ReLU and ``out_scale`` as above: per-step estimates, trained with the same
L1 loss (Eq. 2). ``graph=False`` (suffix ``-nograph``) is its ablation: the
graph-feature part of the input is zeros, whatever the feature holds, so the
estimate does not depend on it at all; what the full variant gains over it
is what the graph feature carries.

The hybrid (``residual="floor_gbt"``, suffix ``-resid-gbt``; beyond the paper, and *not* a pure learned
module): the ``full`` module's input vector also holds floor_gbt's T_f per-step estimates (m, standardised
with the rest), and its output is ReLU(floor + ``out_scale`` * MLP(...)): floor_gbt's estimate plus a learned
correction, trained with the same L1 loss. The decoder starts at zero, so the untrained hybrid is floor_gbt
exactly. The floor estimates come from :func:`satp.stages.sa.hybrid_floor` (cross-fitted by record on the
training rows); :meth:`SAModule.forward` takes them as ``floor`` (N, T_f).

Parameter count with the paper's configuration (concat-lstm-distance, F = 64):
Seq2Seq 78,242 + encoder 250 + LSTM 40,800 + decoder 51 = **119,343**, which with
the 496,302-parameter GRIP++ predictor gives Table I's 615,645.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from satp.contracts.methods import (ALL_FUSIONS, ESTIMATORS, FRAMES, FULL, FUSIONS, LABELS,  # noqa: F401 (FUSIONS: re-exported)
                                   variant_name)

from satp.models.grip import Seq2Seq

LABEL_DIM = {"distance": 1, "position": 2, "velocity": 2}
MIN_MOVE = 0.05  # m: below this the last step gives no heading (0.1 m/s at 2 Hz)


@dataclass
class SAConfig:
    feature_dim: int = 64
    history: int = 6
    future: int = 6
    fusion: str = "concat"
    estimator: str = "lstm"
    label: str = "distance"
    gf_hidden: int = 60  # Seq2Seq GRU hidden size (GRIP++'s)
    gf_layers: int = 2
    hidden: int = 50  # error-estimation width (encoder out, LSTM hidden)
    layers: int = 2
    conv_kernel: int = 3
    dropout: float = 0.0
    frame: str = "world"  # beyond the paper: "agent" rotates inputs into the heading frame
    kinematics: bool = False  # beyond the paper: the agent's own history as an input
    graph: bool = True  # fusion "full": False zeroes the graph feature (the -nograph ablation)
    rich_hidden: int = 256  # fusion "full": MLP width
    rich_layers: int = 2  # fusion "full": hidden layers
    residual: str | None = None  # fusion "full": "floor_gbt" = the hybrid (est = floor estimate + correction)

    def __post_init__(self):
        for name, allowed in (("fusion", ALL_FUSIONS), ("estimator", ESTIMATORS), ("label", LABELS),
                              ("frame", FRAMES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"SAConfig.{name} = {getattr(self, name)!r}; expected one of {allowed}")
        if self.frame == "agent" and self.label != "distance":
            raise ValueError(f"SAConfig.frame = 'agent' needs label 'distance' (rotation invariant), got {self.label!r}")
        if self.fusion == FULL or self.residual is not None:  # the combinations variant_name spells (raises)
            variant_name(self.fusion, self.estimator, self.label, frame=self.frame, kinematics=self.kinematics,
                         graph=self.graph, residual=self.residual)
        elif not self.graph:
            raise ValueError(f"SAConfig.graph = False needs fusion {FULL!r}, got {self.fusion!r}")

    @property
    def full(self) -> bool:
        return self.fusion == FULL

    @property
    def full_dim(self) -> int:
        """Length of the full module's input vector: graph T_h F + history 2 T_h + prediction 2 T_f + kinematics
        (:func:`full_inputs`), + the floor's T_f per-step estimates for a hybrid (``residual``)."""
        th, tf = self.history, self.future
        kin = (th - 1) + (th - 2) + (th - 2) + tf + (tf - 1) + 1
        return th * self.feature_dim + 2 * th + 2 * tf + kin + (tf if self.residual else 0)

    @property
    def needs_hist(self) -> bool:
        return self.frame == "agent" or self.kinematics

    def to_dict(self) -> dict:
        """The fields; ``residual`` only when set, so a non-hybrid variant's config (and the manifest hashed
        from it) is what it was before the field existed."""
        d = asdict(self)
        if d["residual"] is None:
            del d["residual"]
        return d

    @property
    def out_dim(self) -> int:
        return LABEL_DIM[self.label]

    @property
    def fused_dim(self) -> int:
        return (4 if self.fusion == "concat" else 2) + (2 * self.history if self.kinematics else 0)


class _PerStepMLP(nn.Module):
    def __init__(self, width: int, layers: int):
        super().__init__()
        mods: list[nn.Module] = []
        for _ in range(layers):
            mods += [nn.Linear(width, width), nn.ReLU()]
        self.net = nn.Sequential(*mods)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.net(h)


class _StepConv(nn.Module):
    def __init__(self, width: int, layers: int, kernel: int):
        super().__init__()
        mods: list[nn.Module] = []
        for _ in range(layers):
            mods += [nn.Conv1d(width, width, kernel, padding=kernel // 2), nn.ReLU()]
        self.net = nn.Sequential(*mods)

    def forward(self, h: torch.Tensor) -> torch.Tensor:  # (N, T, C)
        return self.net(h.transpose(1, 2)).transpose(1, 2)


class _StepLSTM(nn.Module):
    def __init__(self, width: int, layers: int, dropout: float):
        super().__init__()
        self.lstm = nn.LSTM(width, width, layers, batch_first=True, dropout=dropout if layers > 1 else 0.0)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.lstm(h)[0]


class SAModule(nn.Module):
    """Self-awareness module: ``forward(feature (N,T_h,F), pred (N,T_f,2)) -> (N, T_f, D)`` metres."""

    def __init__(self, cfg: SAConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or SAConfig()
        c, w, d = cfg.fused_dim, cfg.hidden, cfg.out_dim
        # fusion "full": no Seq2Seq (gf None: the runners then never fuse it with the predictor's decoders)
        self.gf = None if cfg.full else Seq2Seq(cfg.feature_dim, 2, cfg.gf_hidden, cfg.gf_layers, cfg.dropout)
        if cfg.full:
            mods: list[nn.Module] = []
            width = cfg.full_dim
            for _ in range(cfg.rich_layers):
                mods += [nn.Linear(width, cfg.rich_hidden), nn.ReLU()]
                width = cfg.rich_hidden
            self.encoder, self.temporal = nn.Sequential(*mods), nn.Identity()
            self.decoder = nn.Linear(width, cfg.future * d)
            n_rest = cfg.full_dim - cfg.history * cfg.feature_dim
            self.register_buffer("rich_mean", torch.zeros(n_rest))
            self.register_buffer("rich_std", torch.ones(n_rest))
        elif cfg.estimator == "none":
            self.encoder, self.temporal, self.decoder = nn.Identity(), nn.Identity(), nn.Linear(c, d)
        else:
            self.encoder = nn.Sequential(nn.Linear(c, w), nn.ReLU())
            self.temporal = {"lstm": lambda: _StepLSTM(w, cfg.layers, cfg.dropout),
                             "mlp": lambda: _PerStepMLP(w, cfg.layers),
                             "conv": lambda: _StepConv(w, cfg.layers, cfg.conv_kernel)}[cfg.estimator]()
            self.decoder = nn.Linear(w, d)
        # start at est = out_scale (the mean label) so the final ReLU is open for every agent; a hybrid starts
        # at its floor's estimate (a zero correction)
        if cfg.residual:
            nn.init.zeros_(self.decoder.weight)
            nn.init.zeros_(self.decoder.bias)
        else:
            nn.init.constant_(self.decoder.bias, 1.0)
        self.register_buffer("feat_mean", torch.zeros(cfg.feature_dim))
        self.register_buffer("feat_std", torch.ones(cfg.feature_dim))
        self.register_buffer("pos_scale", torch.ones(()))
        self.register_buffer("out_scale", torch.ones(d))

    @torch.no_grad()
    def fit_normalisation(self, feature: torch.Tensor, pred: torch.Tensor, label: torch.Tensor,
                          hist: torch.Tensor | None = None, floor: torch.Tensor | None = None) -> None:
        """Set the buffers from training rows: feature (N,T_h,F), pred (N,T_f,2), label (N,T_f,D);
        ``hist`` (N,T_h,2) for fusion ``full`` (its ``rich_mean`` / ``rich_std``); ``floor`` (N,T_f) m,
        the floor's estimates, for a hybrid."""
        f = feature.double().reshape(-1, feature.shape[-1])
        self.feat_mean.copy_(f.mean(0).float())
        self.feat_std.copy_(f.std(0, unbiased=False).clamp(min=1e-3).float())
        self.pos_scale.copy_(pred.double().pow(2).mean().sqrt().clamp(min=1e-3).float())
        self.out_scale.copy_(label.double().reshape(-1, label.shape[-1]).mean(0).clamp(min=1e-3).float())
        if self.cfg.full:
            if hist is None:
                raise ValueError("SA fusion 'full' needs hist to fit its normalisation")
            rest = self._rest_inputs(pred.double(), hist.double(), None if floor is None else floor.double())
            self.rich_mean.copy_(rest.mean(0).float())
            self.rich_std.copy_(rest.std(0, unbiased=False).clamp(min=1e-3).float())

    def _rest_inputs(self, pred: torch.Tensor, hist: torch.Tensor, floor: torch.Tensor | None = None) -> torch.Tensor:
        """Fusion ``full``'s non-graph inputs (N, full_dim - T_h F), unstandardised (module docstring); a
        hybrid's end with the floor's per-step estimates ``floor`` (N, T_f) m."""
        rot = heading_rotation(hist)
        x = full_inputs(pred @ rot.to(pred.dtype), hist @ rot.to(hist.dtype), self.pos_scale.to(pred.dtype))
        if self.cfg.residual:
            if floor is None:
                raise ValueError(f"SA hybrid (residual {self.cfg.residual!r}) needs the floor's estimate (floor=)")
            x = torch.cat([x, floor.to(x.dtype)], dim=-1)
        return x

    def forward_full(self, feature: torch.Tensor, pred: torch.Tensor, hist: torch.Tensor | None,
                     floor: torch.Tensor | None = None) -> torch.Tensor:
        """Fusion ``full``: (N,T_h,F), (N,T_f,2), (N,T_h,2) -> (N, T_f, D) metres (module docstring).

        A hybrid (``cfg.residual``): ``floor`` (N, T_f) the floor's per-step estimate (m) is an input too, and
        the output is ReLU(floor + out_scale * MLP(...)): the floor's estimate plus a learned correction (the
        decoder starts at zero, so an untrained hybrid is the floor exactly)."""
        if hist is None:
            raise ValueError("SA fusion 'full' needs hist")
        dt = feature.dtype
        rest = (self._rest_inputs(pred.to(dt), hist.to(dt), floor) - self.rich_mean) / self.rich_std
        g = self.normalise(feature).flatten(1) if self.cfg.graph else feature.new_zeros(
            (feature.shape[0], self.cfg.history * self.cfg.feature_dim))
        h = self.encoder(torch.cat([g, rest], dim=-1))
        out = self.decoder(h).reshape(-1, self.cfg.future, self.cfg.out_dim)
        if self.cfg.residual:
            return torch.relu(floor.to(dt)[..., None] + out * self.out_scale)
        return torch.relu(out) * self.out_scale

    def process_feature(self, feature: torch.Tensor) -> torch.Tensor:
        """(N, T_h, F) -> (N, T_f, 2): the Seq2Seq with first decoding input 0."""
        x = self.normalise(feature)
        zero = x.new_zeros((x.shape[0], 1, 2))
        return self.gf(x, zero, self.cfg.future)

    def fuse(self, g: torch.Tensor, pred: torch.Tensor, hist: torch.Tensor | None = None) -> torch.Tensor:
        if self.cfg.needs_hist and hist is None:
            raise ValueError(f"SA variant frame={self.cfg.frame} kinematics={self.cfg.kinematics} needs hist")
        if self.cfg.frame == "agent":
            rot = heading_rotation(hist)
            pred, hist = pred @ rot, hist @ rot
        p = pred / self.pos_scale
        if self.cfg.fusion == "concat":
            out = torch.cat([g, p], dim=-1)
        elif self.cfg.fusion == "add":
            out = g + p
        else:
            out = g
        if self.cfg.kinematics:
            k = (hist / self.pos_scale).flatten(1)[:, None].expand(-1, out.shape[1], -1)
            out = torch.cat([out, k.to(out.dtype)], dim=-1)
        return out

    def normalise(self, feature: torch.Tensor) -> torch.Tensor:
        """The graph-feature Seq2Seq's input: (feature - mean) / std, (N, T_h, F)."""
        return (feature - self.feat_mean) / self.feat_std

    def estimate(self, g: torch.Tensor, pred: torch.Tensor, hist: torch.Tensor | None = None) -> torch.Tensor:
        """Fusion + error estimation on the processed feature g (N, T_f, 2) -> (N, T_f, D).

        ``hist`` (N, T_h, 2): history positions relative to the last observed one (m), for the
        ``frame="agent"`` and ``kinematics`` variants (ignored by the paper's)."""
        hist = hist.to(g.dtype) if hist is not None else None
        h = self.temporal(self.encoder(self.fuse(g, pred.to(g.dtype), hist)))
        return torch.relu(self.decoder(h)) * self.out_scale

    def forward(self, feature: torch.Tensor, pred: torch.Tensor, hist: torch.Tensor | None = None,
                floor: torch.Tensor | None = None) -> torch.Tensor:
        """-> (N, T_f, D) m; ``floor`` (N, T_f): the floor's estimate, for a hybrid only (``cfg.residual``)."""
        if self.cfg.full:
            return self.forward_full(feature, pred, hist, floor)
        return self.estimate(self.process_feature(feature), pred, hist)


def _turns(steps: torch.Tensor) -> torch.Tensor:
    """(N, K, 2) consecutive displacements -> (N, K - 1) signed turning angles between them (rad)."""
    a, b = steps[:, :-1], steps[:, 1:]
    cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    dot = (a * b).sum(-1)
    return torch.atan2(cross, dot)


def full_inputs(pred: torch.Tensor, hist: torch.Tensor, pos_scale: torch.Tensor) -> torch.Tensor:
    """Fusion ``full``'s non-graph inputs: pred (N,T_f,2) and hist (N,T_h,2) in the agent frame (m,
    relative to the last observed position) -> (N, 2 T_h + 2 T_f + kinematics): hist / pos_scale,
    pred / pos_scale, history step lengths (T_h - 1, m), their differences (T_h - 2), history turning
    angles (T_h - 2, rad), predicted step lengths (T_f, from p_0 = 0), predicted turning angles
    (T_f - 1) and the predicted path length (m)."""
    hs = torch.diff(hist, dim=1)
    ps = _steps(pred)
    hlen, plen = torch.linalg.vector_norm(hs, dim=-1), torch.linalg.vector_norm(ps, dim=-1)
    return torch.cat([(hist / pos_scale).flatten(1), (pred / pos_scale).flatten(1), hlen, torch.diff(hlen, dim=1),
                      _turns(hs), plen, _turns(ps), plen.sum(1, keepdim=True)], dim=-1)


def heading_rotation(hist: torch.Tensor) -> torch.Tensor:
    """(N, T_h, 2) history relative to the last observed position -> (N, 2, 2) rotations R with
    ``x @ R`` = x in the agent's heading frame (x axis along the heading; see the module docstring)."""
    last = -hist[:, -2]  # p(t0) - p(t0 - dt), as p(t0) = 0
    whole = -hist[:, 0]
    use_last = torch.linalg.vector_norm(last, dim=-1, keepdim=True) >= MIN_MOVE
    d = torch.where(use_last, last, whole)
    n = torch.linalg.vector_norm(d, dim=-1, keepdim=True)
    moving = n >= MIN_MOVE
    c = torch.where(moving, d[:, :1] / n.clamp(min=1e-9), torch.ones_like(n))
    s = torch.where(moving, d[:, 1:] / n.clamp(min=1e-9), torch.zeros_like(n))
    # row vectors: [x, y] @ [[c, -s], [s, c]] = [x c + y s, -x s + y c] (rotation by -heading)
    return torch.stack([torch.cat([c, -s], -1), torch.cat([s, c], -1)], dim=1)


# -- labels and estimates -----------------------------------------------------------------
def _steps(p: torch.Tensor) -> torch.Tensor:
    """(N, T, 2) positions relative to p_0 = 0 -> per-step displacements (N, T, 2)."""
    return torch.diff(p, dim=1, prepend=torch.zeros_like(p[:, :1]))


def make_label(pred: torch.Tensor, gt: torch.Tensor, label: str) -> torch.Tensor:
    """Training label (N, T_f, D), metres, from pred/gt (N, T_f, 2) relative to the last observed position."""
    if label == "distance":
        return torch.linalg.vector_norm(pred - gt, dim=-1, keepdim=True)
    if label == "position":
        return (pred - gt).abs()
    if label == "velocity":
        return (_steps(pred) - _steps(gt)).abs()
    raise ValueError(f"label {label!r}; expected one of {LABELS}")


def step_estimates(out: torch.Tensor, label: str) -> torch.Tensor:
    """Module output (N, T_f, D) -> per-step Euclidean error estimate est (N, T_f), metres."""
    if label == "distance":
        return out[..., 0]
    if label == "position":
        return torch.linalg.vector_norm(out, dim=-1)
    if label == "velocity":
        return torch.linalg.vector_norm(out.cumsum(1), dim=-1)
    raise ValueError(f"label {label!r}; expected one of {LABELS}")


def scores(est: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """est (N, T_f) -> (score_ade (N,) = mean over steps, score_fde (N,) = last step)."""
    return est.mean(1), est[:, -1]


def sa_loss(out: torch.Tensor, label: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 2: mean over the T_f steps (and the D values) of |label - estimate|, averaged over agents.

    ``mask`` (N, T_f) restricts the mean to valid steps (joint training on windows).
    """
    d = (label - out).abs().mean(-1)  # (N, T_f)
    if mask is None:
        return d.mean()
    m = mask.to(d.dtype)
    return (d * m).sum() / m.sum().clamp(min=1.0)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())

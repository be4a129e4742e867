"""The motion-uncertainty (MU) baseline predictor (Sec. IV-C-1), maneuver-based.

The paper adds "a maneuver classification module" to the predictor "as
mentioned in [37]" (its [37] is Shao et al., arXiv 2301.04421, failure
detection for motion prediction). The form here is that of Deo & Trivedi's
maneuver-based prediction (maneuver LSTMs / convolutional social pooling,
2018): *semantic* maneuver classes labelled from the ground-truth future
(:func:`maneuver_labels`, thresholds in the constants block below), decoders
conditioned on the maneuver's one-hot code, trained on the true maneuver:

* encoder: GRIP++'s (the graph feature of Fig. 2, unchanged);
* maneuver-conditioned trajectories: the three Seq2Seq GRU decoders of
  :class:`~satp.models.grip.GripPredictor` read the graph feature sequence
  with the maneuver's one-hot code concatenated at every history step
  (input 64 + K), and their average is the trajectory of that maneuver; all
  K maneuvers are decoded in one batched pass (K x N rows, maneuver-major,
  :meth:`MUPredictor.decode_modes`);
* a maneuver classifier: an MLP on the agent's flattened graph feature
  (T_h x 64 -> ``cls_hidden`` -> ReLU -> K logits).

Training (:func:`mu_loss`): the trajectory loss of the trajectory decoded
under the agent's TRUE maneuver (the stage-1 predictor's loss: mean Euclidean
distance over the observed future steps) plus ``ce_weight`` x the
cross-entropy of the classifier against the true maneuver. Inference: the
prediction whose error is measured is the trajectory of the most probable
maneuver; NMaP and the probability-weighted APE / FPE are computed from the
K maneuvers' trajectories and probabilities by :mod:`satp.stages.baselines`.

Parameters with GRIP++'s configuration (V = 120) and K = 4: encoder 261,576
+ decoders 3 x 78,962 = 236,886 (each 720 above GRIP++'s for the 4 one-hot
inputs) + classifier 389 x 192 + 4 = 74,692 -> **573,154**, 188 (0.03 %)
above the paper's 572,966 (Table I); ``cls_hidden`` = 191 would give 572,765
(201 below).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch import nn
from torch.nn import functional as F

from satp.models.grip import GripConfig, GripPredictor, Seq2Seq

# -- maneuver classes and their labels (one place; used by training and the tests) --------------------
# Frame: world x east, y north, angles counter-clockwise positive, so a LEFT turn has delta > 0.
# heading0: the agent's heading at t0 (windows features channel 2, rad, world frame); future
# positions are relative to the agent's position at t0 (p_0 = 0), observed where fut_mask is set.
#   L      = last observed future step (1..T_f); an agent without an observed future gets label NO_LABEL;
#   path   = length of the polyline through t0 and the observed future positions in order (m);
#   stationary          when path < STATIONARY_M * L / T_f (the threshold scales with the observed span:
#                       1.5 m over the full 3 s future = mean speed below 0.5 m/s, whatever T_f and L);
#   end direction psi   = direction of p_L - p_j, p_j the latest observed point before L (t0 included)
#                       at least CHORD_M from p_L (t0 when none is), i.e. the last future displacement,
#                       lengthened to CHORD_M so position noise of a slow agent does not become heading;
#   delta  = wrap(psi - heading0) in (-180, 180] degrees;
#   straight |delta| < TURN_DEG; left TURN_DEG <= delta < UTURN_DEG; right -UTURN_DEG < delta <= -TURN_DEG;
#   uturn_or_stationary |delta| >= UTURN_DEG, or stationary (checked first).
MANEUVERS = ("straight", "left", "right", "uturn_or_stationary")
STRAIGHT, LEFT, RIGHT, UTURN_OR_STATIONARY = range(4)
NO_LABEL = -1  # no observed future step: no maneuver (skipped by the loss)
K = len(MANEUVERS)
TURN_DEG = 30.0
UTURN_DEG = 150.0
STATIONARY_M = 1.5  # m over the whole future (T_f steps), scaled by L / T_f
CHORD_M = 0.5  # m


def maneuver_labels(heading0: torch.Tensor, fut: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Semantic maneuver label (N,) int64 in 0..K-1 (:data:`MANEUVERS`), or :data:`NO_LABEL`.

    Args:
        heading0: (N,) heading at t0 (rad, world frame, counter-clockwise from +x).
        fut: (N, T_f, 2) true future positions relative to the position at t0 (m).
        mask: (N, T_f) future step observed (partly observed futures: only those steps are used).

    Rules and thresholds: the constants block above.
    """
    N, T, _ = fut.shape
    dev = fut.device
    f = fut.detach().double()
    pts = torch.cat([f.new_zeros(N, 1, 2), f], 1)  # (N, T + 1, 2): index 0 = t0
    ok = torch.cat([torch.ones(N, 1, dtype=torch.bool, device=dev), mask.bool().to(dev)], 1)
    ar = torch.arange(T + 1, device=dev).expand(N, T + 1)
    obs_i = torch.where(ok, ar, torch.full_like(ar, -1))
    L = obs_i.max(1).values  # (N,) last observed index, 0 = none
    rows = torch.arange(N, device=dev)
    # path length: each observed point j >= 1 joined to the previous observed point
    prev = torch.cummax(obs_i, 1).values[:, :-1].clamp(min=0)  # (N, T): latest observed index < j, j = 1..T
    seg = torch.linalg.vector_norm(pts[:, 1:] - torch.gather(pts, 1, prev[..., None].expand(N, T, 2)), dim=-1)
    path = (seg * ok[:, 1:]).sum(1)
    still = path < STATIONARY_M * L.double() / T
    # end direction: the latest observed point before L at least CHORD_M from p_L (t0 when none)
    pL = pts[rows, L]
    far = torch.linalg.vector_norm(pL[:, None] - pts, dim=-1) >= CHORD_M
    cand = ok & (ar < L[:, None]) & far
    j = torch.where(cand, ar, torch.zeros_like(ar)).max(1).values
    end = pL - pts[rows, j]
    d = torch.atan2(end[:, 1], end[:, 0]) - heading0.detach().double().to(dev)
    delta = torch.rad2deg(torch.atan2(torch.sin(d), torch.cos(d)))
    lab = torch.full((N,), STRAIGHT, dtype=torch.long, device=dev)
    lab = torch.where(delta >= TURN_DEG, torch.full_like(lab, LEFT), lab)
    lab = torch.where(delta <= -TURN_DEG, torch.full_like(lab, RIGHT), lab)
    lab = torch.where((delta.abs() >= UTURN_DEG) | still, torch.full_like(lab, UTURN_OR_STATIONARY), lab)
    return torch.where(L > 0, lab, torch.full_like(lab, NO_LABEL))


@dataclass
class MUConfig:
    grip: GripConfig = field(default_factory=GripConfig)
    cls_hidden: int = 192  # chosen for the paper's parameter count (module docstring)
    history: int = 6  # T_h, the classifier's input length
    ce_weight: float = 1.0

    @property
    def maneuvers(self) -> int:
        return K

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "MUConfig":
        d = dict(d)
        if "modes" in d:
            raise ValueError("MU checkpoint from the learned winner-takes-all modes (before the semantic maneuver "
                             "classes); retrain it: satp train baseline mu DATA_DIR --run RUN_DIR --force")
        return cls(grip=GripConfig(**d.pop("grip")), **d)


class MUPredictor(GripPredictor):
    """GRIP++ encoder + maneuver-conditioned decoders + maneuver classifier. See the module docstring."""

    def __init__(self, cfg: MUConfig | None = None):
        cfg = cfg or MUConfig()
        super().__init__(cfg.grip)
        self.mu_cfg = cfg
        g = cfg.grip
        self.decoders = nn.ModuleList(
            [Seq2Seq(g.channels + K, 2, g.hidden, g.rnn_layers, g.dropout) for _ in range(g.n_decoders)]
        )
        self.classifier = nn.Sequential(
            nn.Flatten(1), nn.Linear(cfg.history * g.channels, cfg.cls_hidden), nn.ReLU(), nn.Linear(cfg.cls_hidden, K)
        )

    @staticmethod
    def condition(feat: torch.Tensor, maneuver: torch.Tensor) -> torch.Tensor:
        """feat (N, T_h, C), maneuver (N,) in 0..K-1 -> (N, T_h, C + K): the one-hot code at every step."""
        code = torch.zeros(len(maneuver), K, dtype=feat.dtype, device=feat.device)
        code[torch.arange(len(maneuver), device=feat.device), maneuver] = 1.0
        return torch.cat([feat, code[:, None].expand(-1, feat.shape[1], -1)], -1)

    def decode_maneuver(self, feat: torch.Tensor, last: torch.Tensor, maneuver: torch.Tensor) -> torch.Tensor:
        """feat (N, T_h, 64), last (N, 1, 2), maneuver (N,) -> per-step displacements (N, T_f, 2) under it."""
        return self.decode_packed(self.condition(feat, maneuver), last)

    def decode_modes(self, feat: torch.Tensor, last: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """feat (N, T_h, 64), last (N, 1, 2) -> disp (N, K, T_f, 2) of every maneuver (one batched pass), logits (N, K)."""
        N = len(feat)
        man = torch.arange(K, device=feat.device).repeat_interleave(N)  # maneuver-major: row k * N + n
        disp = self.decode_maneuver(feat.repeat(K, 1, 1), last.repeat(K, 1, 1), man)
        return disp.view(K, N, *disp.shape[1:]).transpose(0, 1), self.classifier(feat)

    def encode_packed(self, x: torch.Tensor, A: torch.Tensor, present: torch.Tensor | None = None):
        """-> feat (N, T_h, 64), last (N, 1, 2) last observed displacement, idx (N,) flat slot b * V + v."""
        g = self.encode(x, A)
        B, _, _, V = x.shape
        idx = (torch.arange(B * V, device=x.device) if present is None
               else present.reshape(-1).nonzero(as_tuple=False).squeeze(1))
        return self.pack(g, idx), self.pack(x[:, :2, -1:, :], idx), idx

    def forward_modes(self, x: torch.Tensor, A: torch.Tensor, present: torch.Tensor | None = None):
        """x (B, C, T_h, V), A (B, K_hop, V, V), present (B, V) ->
        disp (N, K, T_f, 2), logits (N, K), feat (N, T_h, 64), idx (N,) flat slot b * V + v."""
        feat, last, idx = self.encode_packed(x, A, present)
        disp, logits = self.decode_modes(feat, last)
        return disp, logits, feat, idx

    def forward(self, x: torch.Tensor, A: torch.Tensor, present: torch.Tensor | None = None):
        """Same contract as GripPredictor.forward: disp (N, T_f, 2) of the most probable maneuver, feat, idx.

        Decodes only that maneuver (equal to ``forward_modes``' row of the argmax).
        """
        feat, last, idx = self.encode_packed(x, A, present)
        best = self.classifier(feat).argmax(1)
        return self.decode_maneuver(feat, last, best), feat, idx


def mu_loss(disp: torch.Tensor, logits: torch.Tensor, labels: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor,
            ce_weight: float = 1.0) -> torch.Tensor:
    """Trajectory loss of the true maneuver's trajectory + ce_weight * cross-entropy on the true maneuver.

    Args:
        disp: (N, T_f, 2) per-step displacements decoded under the TRUE maneuver; positions = cumsum over T_f.
        logits: (N, K) classifier logits.
        labels: (N,) true maneuver (:func:`maneuver_labels`); :data:`NO_LABEL` rows are skipped.
        gt: (N, T_f, 2) true positions relative to the last observed position (m).
        mask: (N, T_f) future step observed.

    Returns: mean Euclidean distance over the observed future steps of the labelled agents (as the stage-1
    predictor's loss) + ce_weight * mean CE(logits, labels) over those agents.
    """
    m = mask.to(disp.dtype)
    keep = (labels >= 0) & (m.sum(-1) > 0)
    if not bool(keep.any()):
        return disp.sum() * 0.0 + logits.sum() * 0.0
    err = torch.sqrt(((disp.cumsum(1) - gt.to(disp.dtype)) ** 2).sum(-1) + 1e-12)  # (N, T_f)
    mk = m[keep]
    reg = (err[keep] * mk).sum() / mk.sum()
    return reg + ce_weight * F.cross_entropy(logits[keep], labels[keep])

"""Online self-aware prediction: frames of agent states in, trajectories with error estimates out.

>>> p = SelfAwarePredictor.from_run("runs/demo/run", method="sa", variant="concat-lstm-distance")
>>> for frame in frames:             # one frame = all agents at one time t (s)
...     r = p.step(frame)             # StepResult; r.n == 0 until an agent has a full history
...     r.pred, r.est, r.radius, r.alarm

Each frame passes through :class:`satp.online.history.GridHistory` (the offline
resampler onto the run's grid, hz from the windows' meta.json); when the frame
closes a grid time t0, the window whose last history frame is t0 is built
with the windows builder's own code and the frozen models run on it
(:mod:`satp.online.methods`). Outputs equal the batch pipeline's predictions
and diagnostics for the same window (``tests/online``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from satp.contracts.paths import run_data_dir
from satp.io import read_json
from satp.online.calibration import Calibration, load_calibration
from satp.online.frames import as_frame
from satp.online.history import GridHistory, Window
from satp.online.methods import Method, load_method


@dataclass
class StepResult:
    """What one :meth:`SelfAwarePredictor.step` returns (N agents reported; N = 0 when no grid time closed).

    t: the frame's time (s); t0: the grid time (s) the prediction is made at (None when none);
    track_id, agent_type, agent_group (N,) str; slot (N,) int: the agent's slot in the window;
    position (N, 2) float64: world position at t0 (m);
    pred (N, T_f, 2) float64: predicted world positions (m) at t0 + (1 .. T_f) / hz;
    est (N, T_f) float64: the method's per-step diagnostic (SA: expected Euclidean error, m) or None;
    radius (N, T_f) float64: conformal radius (m) when the run is calibrated, else None;
    alarm (N,) bool: failure alarm (score_fde = est[:, -1] >= the run's threshold), None when unavailable;
    times (T_f,) float64: the future times (s).
    """

    t: float
    t0: float | None
    track_id: np.ndarray
    agent_type: np.ndarray
    agent_group: np.ndarray
    slot: np.ndarray
    position: np.ndarray
    pred: np.ndarray
    est: np.ndarray | None
    radius: np.ndarray | None
    alarm: np.ndarray | None
    times: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def n(self) -> int:
        return len(self.track_id)

    def to_polars(self):
        """One row per agent and future step: track_id, agent_type, agent_group, slot, t0, step, t, pred_x, pred_y,
        est, radius, alarm (nulls where unavailable)."""
        import polars as pl

        T = self.pred.shape[1] if self.pred.ndim == 3 else 0
        rep = lambda a: np.repeat(a, T)  # noqa: E731
        cols = {"track_id": rep(self.track_id.astype(str)), "agent_type": rep(self.agent_type.astype(str)),
                "agent_group": rep(self.agent_group.astype(str)), "slot": rep(self.slot),
                "t0": np.full(self.n * T, self.t0 if self.t0 is not None else np.nan),
                "step": np.tile(np.arange(1, T + 1), self.n), "t": np.tile(self.times, self.n),
                "pred_x": self.pred[..., 0].ravel(), "pred_y": self.pred[..., 1].ravel()}
        for k in ("est", "radius"):
            v = getattr(self, k)
            cols[k] = v.ravel() if v is not None else np.full(self.n * T, None)
        cols["alarm"] = rep(self.alarm) if self.alarm is not None else np.full(self.n * T, None)
        return pl.DataFrame(cols)


class SelfAwarePredictor:
    """Streaming predictor + diagnostic of a trained run (see the module docstring).

    Args:
        method: a loaded :class:`satp.online.methods.Method`;
        meta: the windows meta.json (hz, history, future, max_agents);
        calibration: joint conformal Q and alarm threshold, or None;
        max_gap: resampling gap (s) of the run (``satp resample --max-gap``);
        min_history: observed history frames an agent needs to be reported (default all T_h, the
            windows' target rule for the history); every present agent still enters the graph.
    """

    def __init__(self, method: Method, meta: dict, calibration: Calibration | None = None, max_gap: float = 0.5,
                 min_history: int | None = None, device: torch.device | None = None):
        self.method, self.meta, self.calibration = method, meta, calibration
        self.hz, self.H, self.T = float(meta["hz"]), int(meta["history"]), int(meta["future"])
        self.V = int(meta["max_agents"])
        self.min_history = self.H if min_history is None else int(min_history)
        if not 1 <= self.min_history <= self.H:
            raise ValueError(f"min_history must be in 1..{self.H}, got {min_history}")
        self.history = GridHistory(self.hz, self.H, self.V, max_gap)
        self.last_window: Window | None = None
        self.last_batch: dict | None = None
        self.device = device

    @classmethod
    def from_run(cls, run_dir: str | Path, method: str = "sa", variant: str | None = None, device: str = "auto",
                 dataset: str | None = None, alpha: float = 0.1, min_history: int | None = None,
                 data_dir: str | Path | None = None, mondrian: bool = False) -> "SelfAwarePredictor":
        """Load RUN_DIR's frozen predictor and ``method`` once (``sa`` with ``variant``, ``predictor``, or a baseline:
        mu_nmap, mu_entropy, mc_dropout, ensemble, ae). ``dataset`` picks the calibration rows (None: the first
        calibrated dataset); ``alpha``: the tube's miscoverage level; ``mondrian``: one conformal multiplier per
        agent group (coverage within each group) instead of one for all. A pipeline ``--out`` folder is accepted."""
        run = Path(run_dir)
        if not run.exists():
            raise FileNotFoundError(f"{run}: no such run folder")
        if (run / "run").is_dir() and not (run / "run.json").exists():
            run = run / "run"
        data = Path(data_dir) if data_dir is not None else run_data_dir(run)
        from satp.commit import settle

        settle(data)  # one state of each folder (a commit a killed writer left half done is finished first)
        settle(run)
        mpath = data / "windows" / "meta.json"
        if not mpath.exists():
            raise FileNotFoundError(f"{mpath}: missing; run `satp build-windows {data}`")
        meta = read_json(mpath)
        m = load_method(run, method, variant, device)
        cal_key = ("constant", "predictor") if m.method == "predictor" else (
            ("mu_nmap" if m.method == "mu_nmap" else m.method), m.variant)
        cal = load_calibration(run, *cal_key, dataset=dataset, alpha=alpha, mondrian=mondrian)
        rs = data / "tracks_2hz" / "manifest.json"
        max_gap = float(read_json(rs).get("summary", {}).get("max_gap", 0.5)) if rs.exists() else 0.5
        from satp.device import resolve

        return cls(m, meta, cal, max_gap, min_history, resolve(device))

    def reset(self) -> None:
        """Forget every track (a new scene)."""
        self.history.reset()
        self.last_window = self.last_batch = None

    def step(self, frame) -> StepResult:
        """Feed one frame (every agent observed at one time; see :mod:`satp.online.frames`) and predict.

        Predictions are made when the frame closes a grid time t0 (the first frame at or after
        t0 = k / hz); otherwise the result is empty (n = 0, t0 None). Tracks absent from a frame
        are absent at the grid times it closes and are dropped after ``history`` grid frames.
        """
        f = as_frame(frame)
        k = self.history.push(f)
        if k is None:
            return self._empty(f.t)
        w = self.history.window()
        self.last_window = w
        if w is None:
            return self._empty(f.t, k / self.hz)
        a = w.arrays
        sel = a["present"][0] & (a["features"][0, 3].sum(0) >= self.min_history)
        if not sel.any():
            return self._empty(f.t, k / self.hz)
        batch = self._batch(a, sel)
        self.last_batch = batch
        out = self.method.fn(batch)
        idx = out["idx"].cpu().numpy()
        pred_rel = out["pred_rel"].detach().cpu().double().numpy()
        origin = a["origin"][0]
        last = a["hist_xy"][0, :, -1, idx].reshape(-1, 2)  # (N, 2) relative to origin
        pos = origin + last
        pred = pos[:, None, :] + pred_rel
        est = out["est"].detach().cpu().double().numpy() if out["est"] is not None else None
        radius = alarm = None
        if self.calibration is not None:
            radius = self.calibration.radius(est if est is not None else np.ones(pred.shape[:2]),
                                             w.agent_group[idx].astype(str))
            alarm = self.calibration.alarm(est) if est is not None else None
        return StepResult(f.t, k / self.hz, w.ids[idx].astype(str), w.agent_type[idx].astype(str),
                          w.agent_group[idx].astype(str), idx, pos, pred, est, radius, alarm,
                          (k + np.arange(1, self.T + 1)) / self.hz)

    def _batch(self, a: dict, sel: np.ndarray) -> dict:
        """The batch dict of :func:`satp.engine.batches.gather_batch` for the one window; ``target`` = ``sel``."""
        V = self.V
        t = {k: torch.from_numpy(np.ascontiguousarray(a[k])) for k in ("features", "hist_xy", "present", "origin")}
        t["group"] = torch.from_numpy(a["group"].astype(np.int64))
        t["target"] = torch.from_numpy(sel[None])
        t["fut_xy"] = torch.zeros((1, 2, self.T, V), dtype=torch.float64)
        t["fut_mask"] = torch.zeros((1, self.T, V), dtype=torch.bool)
        t["sample_id"] = torch.zeros(1, dtype=torch.int64)
        return t

    def _empty(self, t: float, t0: float | None = None) -> StepResult:
        e = np.zeros(0, dtype=str)
        return StepResult(t, t0, e, e, e, np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros((0, self.T, 2)),
                          None, None, None, np.zeros(0))

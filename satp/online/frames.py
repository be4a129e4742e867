"""One frame of agent states, as given to :meth:`satp.online.SelfAwarePredictor.step`, as numpy columns.

A frame holds every agent observed at one instant: columns ``track_id`` (any
type, compared as strings), ``agent_type`` (canonical type, :mod:`satp.contracts.agents`),
``x``, ``y`` (world metres), ``t`` (seconds on the record's clock, one value per
frame) and optionally ``vx``, ``vy`` (m/s), ``heading`` (rad), ``agent_group``
(derived from ``agent_type`` when absent), ``length``, ``width`` (m). Missing
optional numbers are NaN, which the resampler and the windows builder treat
like null (heading falls back to atan2(vy, vx), then 0). Accepted containers:
a polars DataFrame, a pandas DataFrame or a numpy structured array.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import polars as pl

from satp.contracts.agents import TYPE_TO_GROUP

REQUIRED = ("track_id", "agent_type", "x", "y", "t")
OPTIONAL_NUM = ("vx", "vy", "heading", "length", "width")


@dataclass
class Frame:
    """A validated frame, rows sorted by ``track_id`` (n agents).

    ids (n,) str; agent_type, agent_group (n,) object; t float (s);
    x, y (n,) float64 m; vx, vy (n,) m/s, heading (n,) rad, length, width (n,) m (NaN = unknown).
    """

    ids: np.ndarray
    agent_type: np.ndarray
    agent_group: np.ndarray
    t: float
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    heading: np.ndarray
    length: np.ndarray
    width: np.ndarray
    times: np.ndarray | None = None  # per-row times (s) when rows come from different frames

    def __len__(self) -> int:
        return len(self.ids)

    def row_times(self) -> np.ndarray:
        """(n,) time (s) of every row."""
        return self.times if self.times is not None else np.full(len(self.ids), self.t)


def _columns(frame) -> tuple[list[str], callable]:
    """(column names, getter name -> numpy array) of a polars / pandas frame or a structured array."""
    if isinstance(frame, pl.DataFrame):
        return frame.columns, lambda c: frame[c].to_numpy()
    if isinstance(frame, np.ndarray) and frame.dtype.names:
        return list(frame.dtype.names), lambda c: np.asarray(frame[c])
    if hasattr(frame, "columns") and hasattr(frame, "to_numpy"):  # pandas, without importing it
        return [str(c) for c in frame.columns], lambda c: frame[c].to_numpy()
    raise ValueError(f"frame: expected a polars or pandas DataFrame or a numpy structured array, got {type(frame).__name__}")


def as_frame(frame) -> Frame:
    """Validate and convert one frame; raises ValueError naming the problem (missing column, mixed t, ...)."""
    cols, get = _columns(frame)
    missing = [c for c in REQUIRED if c not in cols]
    if missing:
        raise ValueError(f"frame: missing column(s) {missing}; expected {list(REQUIRED)} (+ optional {list(OPTIONAL_NUM)})")
    ids = np.asarray(get("track_id")).astype(str)
    n = len(ids)
    t = np.asarray(get("t"), dtype=np.float64)
    if n == 0:
        raise ValueError("frame: no rows (a frame must hold at least one agent, for its time t)")
    if not np.isfinite(t).all() or (t != t[0]).any():
        raise ValueError(f"frame: column t must hold one finite time (s) per frame, got {np.unique(t)[:5].tolist()}")
    order = np.argsort(ids, kind="stable")
    ids = ids[order]
    if n > 1 and (ids[1:] == ids[:-1]).any():
        raise ValueError(f"frame: track_id {ids[1:][ids[1:] == ids[:-1]][0]!r} occurs twice at t = {t[0]:g} s")

    def num(c: str) -> np.ndarray:
        v = np.asarray(get(c), dtype=np.float64)[order] if c in cols else np.full(n, np.nan)
        return v

    x, y = num("x"), num("y")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ValueError(f"frame: non-finite x or y at t = {t[0]:g} s")
    atype = np.asarray(get("agent_type")).astype(str).astype(object)[order]
    if "agent_group" in cols:
        group = np.asarray(get("agent_group")).astype(str).astype(object)[order]
    else:
        group = np.array([TYPE_TO_GROUP.get(a, "unknown") for a in atype], dtype=object)
    return Frame(ids, atype, group, float(t[0]), x, y, num("vx"), num("vy"), num("heading"), num("length"),
                 num("width"))

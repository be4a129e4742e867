"""Scenario labels for slicing results: SinD crossing type, signal violation, window maneuver.

Track level (SinD ``Veh_tracks_meta.csv``, kept by ingest in ``vehicle_meta``):

- ``crossing`` from ``CrossType``: ``StraightCross`` -> ``straight``,
  ``LeftTurn`` -> ``left_turn``, ``RightTurn`` -> ``right_turn``, ``Others``
  -> ``other`` (U-turns and the rest); matched case-insensitively after
  stripping surrounding whitespace; any other non-empty value -> ``unknown``;
  empty or missing -> null.
- ``violation`` from ``Signal_Violation_Behavior``: ``No violation of
  traffic lights`` -> ``none``, ``red-light running`` -> ``red_light``,
  ``yellow-light running`` -> ``yellow_light`` (the real files write
  ``"yellow-light running "`` with a trailing space); matched on the
  stripped, lower-cased text (``no violation...`` / ``none``, ``red...``,
  ``yellow...`` / ``amber...``); anything else -> ``unknown``; empty or
  missing -> null.

Window level (:func:`window_maneuver`, from the ground-truth future of one
agent window, so a left-turning track's early straight windows are
``straight``): with ``p_0`` the position at t0 and ``p_1 .. p_T`` the true
future positions (metres, a right-handed x/y frame as SinD's and
INTERACTION's maps, so counter-clockwise = left):

- ``psi_start`` = direction of ``p_j - p_0`` for the first ``j >= 1`` with
  ``|p_j - p_0| >= CHORD_M`` (0.5 m), ``psi_end`` = direction of
  ``p_T - p_j`` for the last ``j <= T - 1`` with ``|p_T - p_j| >= CHORD_M``
  (one 0.5 s step for a moving agent; longer for a slow one, so position
  noise does not turn into heading), and ``dpsi = wrap(psi_end - psi_start)``
  in degrees (for a steady turn about ``(T-1)/T`` of the heading change over
  the 3 s);
- ``uturn_or_stationary`` when the net displacement ``|p_T - p_0|`` is below
  :data:`STATIONARY_M` = 2 m (under 0.67 m/s over a 3 s future; the heading
  change of an agent that barely moves is noise) or ``|dpsi| >=``
  :data:`UTURN_DEG` = 135 degrees;
- otherwise ``straight`` for ``|dpsi| <`` :data:`TURN_DEG` = 30 degrees,
  ``left`` for ``dpsi >= 30``, ``right`` for ``dpsi <= -30``.
"""

from __future__ import annotations

import numpy as np
import polars as pl

CROSSINGS = ("straight", "left_turn", "right_turn", "other", "unknown")
VIOLATIONS = ("none", "red_light", "yellow_light", "unknown")
MANEUVERS = ("straight", "left", "right", "uturn_or_stationary")
STATIONARY_M = 2.0
CHORD_M = 0.5
TURN_DEG = 30.0
UTURN_DEG = 135.0

_CROSS = {"straightcross": "straight", "leftturn": "left_turn", "rightturn": "right_turn", "others": "other"}


def crossing_expr(col: str | pl.Expr) -> pl.Expr:
    """Polars expression: a raw ``CrossType`` string column -> the :data:`CROSSINGS` enum (null when empty)."""
    c = (pl.col(col) if isinstance(col, str) else col).cast(pl.String).str.strip_chars()
    key = c.str.to_lowercase().str.replace_all(r"[\s_-]", "")
    return (pl.when(c.is_null() | (c == "")).then(None)
            .otherwise(key.replace_strict(_CROSS, default="unknown", return_dtype=pl.String)))


def violation_expr(col: str | pl.Expr) -> pl.Expr:
    """Polars expression: a raw ``Signal_Violation_Behavior`` column -> the :data:`VIOLATIONS` enum."""
    c = (pl.col(col) if isinstance(col, str) else col).cast(pl.String).str.strip_chars()
    low = c.str.to_lowercase()
    return (pl.when(c.is_null() | (c == "")).then(None)
            .when(low.str.starts_with("no violation") | (low == "none")).then(pl.lit("none"))
            .when(low.str.starts_with("red")).then(pl.lit("red_light"))
            .when(low.str.starts_with("yellow") | low.str.starts_with("amber")).then(pl.lit("yellow_light"))
            .otherwise(pl.lit("unknown")))


def window_maneuver(p0: np.ndarray, fut: np.ndarray) -> np.ndarray:
    """Maneuver label (N,) of :data:`MANEUVERS` from positions at t0 ``p0`` (N, 2) and true future ``fut`` (N, T, 2).

    Thresholds in the module docstring. Columnar (numpy), no loop over agents.
    """
    p0 = np.asarray(p0, dtype=np.float64)
    fut = np.asarray(fut, dtype=np.float64)
    if fut.ndim != 3 or fut.shape[-1] != 2 or p0.shape != (fut.shape[0], 2):
        raise ValueError(f"window_maneuver: expected p0 (N, 2) and fut (N, T, 2), got {p0.shape} and {fut.shape}")
    N, T, _ = fut.shape
    if N == 0:
        return np.zeros(0, dtype=object)
    path = np.concatenate([p0[:, None], fut], axis=1)  # (N, T + 1, 2): index 0 = t0
    net = path[:, T] - path[:, 0]
    d_s = np.hypot(*(path[:, 1:] - path[:, :1]).transpose(2, 0, 1)) >= CHORD_M  # (N, T): j = 1..T
    d_e = np.hypot(*(path[:, T:] - path[:, :T]).transpose(2, 0, 1)) >= CHORD_M  # (N, T): j = 0..T-1
    j_s = np.where(d_s.any(1), d_s.argmax(1) + 1, T)
    j_e = np.where(d_e.any(1), T - 1 - d_e[:, ::-1].argmax(1), 0)
    r = np.arange(N)
    start = path[r, j_s] - path[:, 0]
    end = path[:, T] - path[r, j_e]
    d = np.arctan2(end[:, 1], end[:, 0]) - np.arctan2(start[:, 1], start[:, 0])
    dpsi = np.degrees(np.arctan2(np.sin(d), np.cos(d)))
    out = np.where(dpsi >= TURN_DEG, "left", np.where(dpsi <= -TURN_DEG, "right", "straight")).astype(object)
    still = (np.hypot(net[:, 0], net[:, 1]) < STATIONARY_M) | (np.abs(dpsi) >= UTURN_DEG)
    out[still] = "uturn_or_stationary"
    return out

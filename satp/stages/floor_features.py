"""Full-history features of the strongest no-learning floor, ``floor_gbt`` (:mod:`satp.stages.floors`).

Pure numpy, vectorised over M cached agents (no loop over rows or steps).
Inputs are what the windows and the stage-1 cache already hold: the agent's
input channels ``features`` (dx, dy in m per step, heading in rad, mask; T_h
steps, the first displacement 0 by construction), the positions of every slot
of its sample at t0 and one step before (m, relative to the sample origin),
the predicted positions ``pred`` relative to the agent's last observed position
(m; the cache's ``pred``) and the agent group. dt = 1 / hz (s).

Every feature is NaN where it is undefined (an unobserved step, no neighbour,
an unknown velocity): scikit-learn's ``HistGradientBoostingRegressor`` routes
missing values to a learned side of each split, so "unobserved" is never
confused with "standing still".

========================= ============ ==========================================================
feature                   unit         definition
========================= ============ ==========================================================
``speed_k`` (k=1..T_h-1)  m/s          |p(k) - p(k-1)| / dt, history step k (k = T_h-1 is t0);
                                       NaN unless steps k-1 and k are observed
``accel_k`` (k=2..T_h-1)  m/s^2        (speed_k - speed_{k-1}) / dt, signed (speeding up > 0)
``dhead_k`` (k=1..T_h-1)  rad          heading(k) - heading(k-1), wrapped to [-pi, pi]; NaN
                                       unless both observed
``hist_path``             m            length of the observed history path (sum of the
                                       observed steps' displacements)
``hist_observed``         steps        observed history steps (t0 included)
``neighbours``            agents       other agents observed at t0 strictly within the graph
                                       radius (the graph's rule)
``nearest``               m            distance to the nearest other agent observed at t0
``closing``               m/s          closing speed of that nearest agent: -d|r|/dt = -(r . u) / |r|
                                       with r its position and u its velocity relative to the
                                       agent (velocities from the last history step; > 0 =
                                       approaching)
``pspeed_k`` (k=1..T_f)   m/s          predicted speed at future step k, |q(k) - q(k-1)| / dt
                                       (q(0) = the last observed position)
``pspeed_diff_k``         m/s          pspeed_k - speed at t0 (the predicted change of speed)
``pred_path``             m            length of the predicted path
``pred_turn``             rad          sum of |turning| between consecutive predicted steps that
                                       both move more than 0.05 m
``pred_curvature``        1/m          pred_turn / pred_path (0 when the path is under 0.1 m)
``pred_lon``, ``pred_lat``  m          final predicted displacement in the agent's heading frame
                                       at t0 (forward, left)
``pred_dir``              rad          direction of the first predicted step minus the heading
                                       at t0, wrapped (0 when that step moves <= 0.05 m)
``group``                 category     agent group code (``AGENT_GROUPS``; unknown -> missing).
                                       The group, not the raw type: the shift set's types
                                       (``truck_bus``, ``pedestrian_bicycle``) never occur in
                                       SinD training rows, their groups do
========================= ============ ==========================================================
"""

from __future__ import annotations

import numpy as np

MOVING = 0.05  # m per step: a predicted step shorter than this has no direction
SHORT_PATH = 0.1  # m: a predicted path shorter than this has curvature 0


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles (rad) wrapped to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def feature_names(T_h: int, T_f: int) -> list[str]:
    """Column names of :func:`gbt_matrix`, in order (``group`` last)."""
    return ([f"speed_{k}" for k in range(1, T_h)] + [f"accel_{k}" for k in range(2, T_h)]
            + [f"dhead_{k}" for k in range(1, T_h)] + ["hist_path", "hist_observed", "neighbours", "nearest",
                                                      "closing"]
            + [f"pspeed_{k}" for k in range(1, T_f + 1)] + [f"pspeed_diff_{k}" for k in range(1, T_f + 1)]
            + ["pred_path", "pred_turn", "pred_curvature", "pred_lon", "pred_lat", "pred_dir", "group"])


def history_kinematics(features: np.ndarray, hz: float) -> dict[str, np.ndarray]:
    """Per-step kinematics of the agent's history.

    Args:
        features: (M, 4, T_h) channels dx, dy (m per step), heading (rad), mask.
    Returns: speed (M, T_h-1) m/s, accel (M, T_h-2) m/s^2, dhead (M, T_h-1) rad, velocity (M, 2) m/s
    at t0, hist_path (M,) m, hist_observed (M,) steps; NaN where undefined (module docstring).
    """
    dt = 1.0 / hz
    d, head, mask = features[:, :2, 1:], features[:, 2], features[:, 3] > 0.5
    ok = mask[:, 1:] & mask[:, :-1]  # (M, T_h-1): step k observed at both ends
    step = np.linalg.norm(d, axis=1)
    speed = np.where(ok, step / dt, np.nan)
    dhead = np.where(ok, wrap(head[:, 1:] - head[:, :-1]), np.nan)
    vel = np.where(ok[:, -1:], d[:, :, -1] / dt, np.nan)
    return {"speed": speed, "accel": np.diff(speed, axis=1) / dt, "dhead": dhead, "velocity": vel,
            "hist_path": np.where(ok, step, 0.0).sum(1), "hist_observed": mask.sum(1).astype(np.float64)}


def neighbour_features(pos: np.ndarray, step: np.ndarray, ok: np.ndarray, present: np.ndarray, slot: np.ndarray,
                       hz: float, radius: float) -> dict[str, np.ndarray]:
    """Count within the radius, nearest distance and its closing speed, for every agent (M,).

    Args:
        pos: (M, 2, V) positions of the sample's slots at t0 (m).
        step: (M, 2, V) their last history displacement (m per step); ok: (M, V) it is observed
            (the slot observed at t0 and one step before).
        present: (M, V) slots observed at t0; slot: (M,) the agent's own slot.
    """
    ar = np.arange(len(slot))
    rel = pos - pos[ar, :, slot][:, :, None]  # (M, 2, V)
    dist = np.linalg.norm(rel, axis=1)
    other = present.copy()
    other[ar, slot] = False
    count = (other & (dist < radius)).sum(1).astype(np.float64)
    d = np.where(other, dist, np.inf)
    j = d.argmin(1)
    near = d[ar, j]
    has = np.isfinite(near)
    vel = np.where(ok[:, None, :], step * hz, np.nan)  # (M, 2, V) m/s
    u = vel[ar, :, j] - vel[ar, :, slot]  # (M, 2)
    r = rel[ar, :, j]
    with np.errstate(invalid="ignore", divide="ignore"):
        closing = -(r * u).sum(1) / near
    return {"neighbours": count, "nearest": np.where(has, near, np.nan),
            "closing": np.where(has & (near > 0), closing, np.nan)}


def prediction_shape(pred: np.ndarray, heading: np.ndarray, speed_t0: np.ndarray, hz: float) -> dict[str, np.ndarray]:
    """Shape of the predicted trajectory.

    Args:
        pred: (M, T_f, 2) predicted positions relative to the last observed position (m).
        heading: (M,) heading at t0 (rad); speed_t0: (M,) speed at t0 (m/s, NaN = unknown).
    Returns: pspeed, pspeed_diff (M, T_f) m/s; pred_path, pred_turn, pred_curvature, pred_lon,
    pred_lat, pred_dir (M,) (module docstring).
    """
    steps = np.diff(np.concatenate([np.zeros_like(pred[:, :1]), pred], axis=1), axis=1)  # (M, T_f, 2)
    length = np.linalg.norm(steps, axis=-1)
    path = length.sum(1)
    theta = np.arctan2(steps[..., 1], steps[..., 0])
    moving = length > MOVING
    turn = np.where(moving[:, 1:] & moving[:, :-1], np.abs(wrap(theta[:, 1:] - theta[:, :-1])), 0.0).sum(1)
    c, s = np.cos(heading), np.sin(heading)
    end = pred[:, -1]
    pspeed = length * hz
    return {"pspeed": pspeed, "pspeed_diff": pspeed - speed_t0[:, None], "pred_path": path, "pred_turn": turn,
            "pred_curvature": np.where(path > SHORT_PATH, turn / np.maximum(path, SHORT_PATH), 0.0),
            "pred_lon": c * end[:, 0] + s * end[:, 1], "pred_lat": -s * end[:, 0] + c * end[:, 1],
            "pred_dir": np.where(moving[:, 0], wrap(theta[:, 0] - heading), 0.0)}


def gbt_matrix(own: np.ndarray, pos: np.ndarray, nstep: np.ndarray, nok: np.ndarray, present: np.ndarray,
               slot: np.ndarray, pred: np.ndarray, group: np.ndarray, hz: float, radius: float) -> np.ndarray:
    """(M, len(feature_names)) float64 feature matrix of :func:`feature_names`.

    Args:
        own: (M, 4, T_h) the agent's input channels; pos, nstep, nok, present: as
            :func:`neighbour_features`; pred: (M, T_f, 2); group: (M,) code, < 0 = unknown.
    """
    h = history_kinematics(own, hz)
    n = neighbour_features(pos, nstep, nok, present, slot, hz, radius)
    p = prediction_shape(pred, own[:, 2, -1].astype(np.float64), h["speed"][:, -1], hz)
    cols = [h["speed"], h["accel"], h["dhead"], h["hist_path"][:, None], h["hist_observed"][:, None],
            *(n[k][:, None] for k in ("neighbours", "nearest", "closing")), p["pspeed"], p["pspeed_diff"],
            *(p[k][:, None] for k in ("pred_path", "pred_turn", "pred_curvature", "pred_lon", "pred_lat", "pred_dir")),
            np.where(group >= 0, group, np.nan).astype(np.float64)[:, None]]
    return np.concatenate(cols, axis=1)

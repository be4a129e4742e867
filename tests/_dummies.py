"""Tiny synthetic fixtures that exercise whole stages without real data or a download.

``make_windows`` writes a windows folder in the exact on-disk format of
:mod:`satp.contracts.window_store` from agents that move with constant velocity plus a
constant turn rate, so a learned predictor has something to learn.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from satp.contracts.agents import AGENT_GROUPS
from satp.contracts.window_store import write_windows

GROUPS = ["small_vehicle", "big_vehicle", "pedestrian", "two_wheeler"]
TYPES = {"small_vehicle": "car", "big_vehicle": "bus", "pedestrian": "pedestrian", "two_wheeler": "bicycle"}


def make_windows(
    out_dir: str | Path,
    n_samples: int = 24,
    V: int = 16,
    T_h: int = 6,
    T_f: int = 6,
    seed: int = 0,
    splits: tuple[str, ...] = ("train", "val", "test"),
    radius: float = 15.0,
    max_hop: int = 2,
    target_policy: str = "full",
) -> Path:
    """Write the windows folder; returns its path.

    ``target_policy="full"`` (default): targets are observed at every history
    and future step. ``"t0"`` (as :func:`satp.data.windows.build_windows`): observed
    at t0 and at least one future step, so targets with missing history steps
    and futures cut short occur (about 20 % of agents each) and every masked
    path runs. The random draws are the same for both policies.
    """
    if target_policy not in ("full", "t0"):
        raise ValueError(f"target_policy must be 'full' or 't0', got {target_policy!r}")
    rng = np.random.default_rng(seed)
    T = T_h + T_f
    dt = 0.5
    S = n_samples
    n_ag = rng.integers(max(2, V // 4), V + 1, size=S)
    present = np.arange(V)[None, :] < n_ag[:, None]
    speed = rng.uniform(0.5, 12.0, size=(S, V))
    yaw0 = rng.uniform(-np.pi, np.pi, size=(S, V))
    rate = rng.normal(0, 0.15, size=(S, V))
    p0 = rng.uniform(-30, 30, size=(S, V, 2))
    t = np.arange(T) * dt
    yaw = yaw0[..., None] + rate[..., None] * t  # (S, V, T)
    vel = speed[..., None, None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)  # (S,V,T,2)
    pos = p0[:, :, None, :] + np.cumsum(vel * dt, axis=2)
    pos += rng.normal(0, 0.02, size=pos.shape)
    origin_world = rng.uniform(-100, 100, size=(S, 2))
    # presence: some agents appear late in the history or leave early in the future
    start = np.where(rng.random((S, V)) < 0.2, rng.integers(0, T_h, size=(S, V)), 0)
    end = np.where(rng.random((S, V)) < 0.2, rng.integers(T_h, T, size=(S, V)), T)
    obs = (np.arange(T)[None, None, :] >= start[..., None]) & (np.arange(T)[None, None, :] < end[..., None])
    obs &= present[..., None]
    obs[..., T_h - 1] &= True
    present_t0 = obs[..., T_h - 1]
    ref = np.where(present_t0[..., None], pos[:, :, T_h - 1], np.nan)
    centre = np.nanmean(ref, axis=1)
    rel = pos - centre[:, None, None, :]
    rel = np.where(obs[..., None], rel, 0.0)
    hist = rel[:, :, :T_h]  # (S,V,T_h,2)
    fut = rel[:, :, T_h:]
    hmask = obs[:, :, :T_h]
    fmask = obs[:, :, T_h:]
    d = np.zeros_like(hist)
    both = hmask[:, :, 1:] & hmask[:, :, :-1]
    d[:, :, 1:] = np.where(both[..., None], hist[:, :, 1:] - hist[:, :, :-1], 0.0)
    heading = np.where(hmask, np.angle(np.exp(1j * yaw[:, :, :T_h])), 0.0)
    features = np.stack([d[..., 0], d[..., 1], heading, hmask.astype(float)], axis=1)  # (S,4,V,T_h)
    features = features.transpose(0, 1, 3, 2).astype(np.float32)
    if target_policy == "full":
        target = present_t0 & fmask.all(-1) & hmask.all(-1)
    else:
        target = present_t0 & fmask.any(-1)
    grp_names = rng.choice(GROUPS, size=(S, V))
    group = np.where(present_t0, np.vectorize(AGENT_GROUPS.index)(grp_names), -1).astype(np.int8)
    arrays = {
        "features": features,
        "hist_xy": hist.transpose(0, 3, 2, 1),
        "fut_xy": fut.transpose(0, 3, 2, 1),
        "fut_mask": fmask.transpose(0, 2, 1),
        "present": present_t0,
        "target": target,
        "origin": centre + origin_world,
        "group": group,
    }
    split = np.array([splits[i % len(splits)] for i in range(S)])
    s_idx, v_idx = np.nonzero(present_t0)
    gnames = np.array(AGENT_GROUPS)[group[s_idx, v_idx]]
    index = pl.DataFrame(
        {
            "sample_id": s_idx.astype(np.int64),
            "dataset": ["sind"] * len(s_idx),
            "record": [f"rec{s % 3}" for s in s_idx],
            "t0": (s_idx * 0.5).astype(np.float64),
            "split": split[s_idx],
            "slot": v_idx.astype(np.int16),
            "track_id": [f"{s}_{v}" for s, v in zip(s_idx, v_idx)],
            "agent_type": [TYPES[g] for g in gnames],
            "agent_group": gnames,
            "is_target": target[s_idx, v_idx],
        }
    )
    samples = pl.DataFrame(
        {
            "sample_id": np.arange(S, dtype=np.int64),
            "dataset": ["sind"] * S,
            "location": ["dummy"] * S,
            "record": [f"rec{s % 3}" for s in range(S)],
            "t0": np.arange(S) * 0.5,
            "split": split,
            "n_agents": present_t0.sum(1).astype(np.int64),
            "n_targets": target.sum(1).astype(np.int64),
            "n_dropped": np.zeros(S, dtype=np.int64),
        }
    )
    meta = {
        "history": T_h, "future": T_f, "hz": 2.0, "max_agents": V, "neighbor_radius": radius,
        "max_hop": max_hop, "channels": ["dx", "dy", "heading", "mask"], "n_samples": S,
    }
    return write_windows(out_dir, arrays, index, samples, meta)

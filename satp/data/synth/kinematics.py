"""From simulated path states to measured, smoothed tracks.

Positions come from the lane path plus the agent's lateral offset and wander;
measurement noise (white, ``noise_m`` metres) is added and then removed in
part by a centred moving average inside each track (like SinD's "smoothed"
tracks). Velocities and accelerations are central differences of the smoothed
positions, so x, v and a are consistent with each other.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from satp.data.synth.motion import SimRows
from satp.data.synth.paths import PathSet
from satp.data.synth.population import Population


@dataclass
class Tracks:
    """Rows sorted by (agent, step); R rows. Units m, m/s, m/s^2, rad."""

    agent: np.ndarray
    k: np.ndarray
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    ax: np.ndarray
    ay: np.ndarray
    yaw: np.ndarray  # body orientation (path tangent)
    heading: np.ndarray  # direction of motion (yaw while nearly stopped)
    s: np.ndarray  # true arc length (not written; for tests)


def _bounds(agent: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-row index of the first and last row of its track (rows sorted by agent)."""
    if len(agent) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    start = np.flatnonzero(np.r_[True, agent[1:] != agent[:-1]])
    run = np.diff(np.r_[start, len(agent)])
    first = np.repeat(start, run)
    return first, first + np.repeat(run, run) - 1


def smooth(x: np.ndarray, first: np.ndarray, last: np.ndarray, half: int) -> np.ndarray:
    """Centred moving average of half-width ``half`` rows, shrunk at track ends."""
    idx = np.arange(len(x))
    h = np.minimum(np.minimum(idx - first, last - idx), half)
    c = np.r_[0.0, np.cumsum(x)]
    return (c[idx + h + 1] - c[idx - h]) / (2 * h + 1)


def diff(x: np.ndarray, first: np.ndarray, last: np.ndarray, dt: float) -> np.ndarray:
    """Central difference inside each track, one-sided at its ends (per second)."""
    idx = np.arange(len(x))
    lo, hi = np.maximum(idx - 1, first), np.minimum(idx + 1, last)
    return (x[hi] - x[lo]) / (np.maximum(hi - lo, 1) * dt)


def coloured_noise(rng: np.random.Generator, n: int, sd: float, half: int = 4) -> np.ndarray:
    """Smooth stationary noise (n,) of standard deviation ~``sd``: white noise, moving-averaged twice.

    Filtered over the whole row array, so there are no edge effects inside a
    track (the noise is stationary; track boundaries do not matter).
    """
    w = rng.normal(0.0, 1.0, n + 4 * half)
    for _ in range(2):
        c = np.r_[0.0, np.cumsum(w)]
        w = (c[2 * half + 1 :] - c[: -2 * half - 1]) / (2 * half + 1)
    return w * sd / max(w.std(), 1e-12) if n > 1 else w[:n] * 0.0


def measure(
    rows: SimRows,
    pop: Population,
    paths: PathSet,
    dt: float,
    rng: np.random.Generator,
    noise_m: float = 0.03,
    min_rows: int = 5,
) -> Tracks:
    """Ground positions, noise, smoothing and derivatives for every recorded row."""
    order = np.lexsort((rows.k, rows.agent))
    agent, k, s, v = rows.agent[order], rows.k[order], rows.s[order], rows.v[order]
    counts = np.bincount(agent, minlength=len(pop.t_arr))
    keep = counts[agent] >= min_rows
    agent, k, s, v = agent[keep], k[keep], s[keep], v[keep]
    xy, yaw = paths.sample(pop.path[agent], s)
    w = pop.wander[agent]
    lat = pop.offset[agent] + w[:, 0] * np.sin(w[:, 1] * k * dt + w[:, 2])
    nx, ny = -np.sin(yaw), np.cos(yaw)
    first, last = _bounds(agent)
    x = xy[:, 0] + lat * nx + coloured_noise(rng, len(agent), noise_m)
    y = xy[:, 1] + lat * ny + coloured_noise(rng, len(agent), noise_m)
    vx, vy = diff(x, first, last, dt), diff(y, first, last, dt)
    ax = smooth(diff(vx, first, last, dt), first, last, 2)
    ay = smooth(diff(vy, first, last, dt), first, last, 2)
    yaw = np.unwrap(yaw) + coloured_noise(rng, len(agent), 0.003)
    yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
    speed = np.hypot(vx, vy)
    heading = np.where(speed > 0.5, np.arctan2(vy, vx), yaw)
    return Tracks(agent, k, x, y, vx, vy, ax, ay, yaw, heading, s)

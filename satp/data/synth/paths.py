"""Lane paths of the synthetic scene, resampled at a fixed arc-length step.

All paths are stored in padded arrays ``xy (P, K, 2)``, ``heading (P, K)``
and ``cap (P, K)`` sampled every ``DS`` metres, so the position of many agents
on many paths is one vectorised gather-and-interpolate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from satp.data.synth.scene import MOVES, RIGHT, STRAIGHT, UTURN, Scene

DS = 0.1  # arc-length step of the path samples (m)


@dataclass
class PathSet:
    """Resampled paths and their per-path attributes (P paths, K samples)."""

    xy: np.ndarray  # (P, K, 2) m
    heading: np.ndarray  # (P, K) rad
    cap: np.ndarray  # (P, K) speed cap for a lateral accel of 1 m/s^2 (m/s)
    length: np.ndarray  # (P,) m
    s_stop: np.ndarray  # (P,) arc length of the stop line / crosswalk start (m)
    s_exit: np.ndarray  # (P,) arc length where the shared exit segment begins (m)
    arm: np.ndarray  # (P,) entry arm
    move: np.ndarray  # (P,) movement code (scene.MOVES); -1 for pedestrians
    lane_in: np.ndarray  # (P,) entry lane key
    lane_out: np.ndarray  # (P,) exit lane key
    jaywalk: np.ndarray  # (P,) bool: pedestrian path off the crosswalks

    def sample(self, path: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N, 2) and headings (N,) at arc lengths ``s`` (N,) on ``path`` (N,)."""
        f = np.clip(s, 0.0, self.length[path]) / DS
        i0 = np.minimum(f.astype(np.int64), self.xy.shape[1] - 2)
        w = (f - i0)[:, None]
        p = self.xy[path, i0] * (1 - w) + self.xy[path, i0 + 1] * w
        h0, h1 = self.heading[path, i0], self.heading[path, i0 + 1]
        dh = (h1 - h0 + np.pi) % (2 * np.pi) - np.pi
        return p, h0 + dh * w[:, 0]

    def cap_at(self, path: np.ndarray, s: np.ndarray) -> np.ndarray:
        i = np.minimum((np.clip(s, 0, None) / DS).astype(np.int64), self.xy.shape[1] - 1)
        return self.cap[path, i]


def _bezier(p0, c0, c1, p1, n=160) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t**2 * c1 + t**3 * p1


def _rounded(points: np.ndarray, radius: float) -> np.ndarray:
    """Dense polyline through ``points`` (M, 2) with corners rounded by quadratic arcs."""
    out = [points[0][None]]
    for k in range(1, len(points) - 1):
        a, b, c = points[k - 1], points[k], points[k + 1]
        ra = min(radius, 0.45 * np.linalg.norm(b - a))
        rc = min(radius, 0.45 * np.linalg.norm(c - b))
        pa = b + (a - b) / np.linalg.norm(a - b) * ra
        pc = b + (c - b) / np.linalg.norm(c - b) * rc
        t = np.linspace(0.0, 1.0, 40)[:, None]
        out.append(np.linspace(out[-1][-1], pa, 20)[1:])
        out.append((1 - t) ** 2 * pa + 2 * (1 - t) * t * b + t**2 * pc)
    out.append(np.linspace(out[-1][-1], points[-1], 40)[1:])
    return np.concatenate(out)


def _resample(poly: np.ndarray) -> tuple[np.ndarray, float]:
    seg = np.hypot(*np.diff(poly, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-9])
    poly = poly[keep]
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poly, axis=0).T))])
    s = np.arange(0.0, cum[-1] + DS, DS)
    s[-1] = min(s[-1], cum[-1])
    return np.stack([np.interp(s, cum, poly[:, 0]), np.interp(s, cum, poly[:, 1])], axis=1), cum[-1]


def _pack(polys: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    res = [_resample(p) for p in polys]
    k = max(len(r[0]) for r in res) + 2
    xy = np.zeros((len(res), k, 2))
    for i, (r, _) in enumerate(res):
        xy[i, : len(r)] = r
        xy[i, len(r) :] = r[-1] + (r[-1] - r[-2]) * np.arange(1, k - len(r) + 1)[:, None]
    d = np.gradient(xy, axis=1)
    heading = np.unwrap(np.arctan2(d[..., 1], d[..., 0]), axis=1)
    kappa = np.abs(np.gradient(heading, DS, axis=1))
    cap = np.sqrt(1.0 / np.maximum(kappa, 1e-4))
    for j in range(k - 2, -1, -1):  # braking-feasible look-ahead (decel 1 m/s^2)
        cap[:, j] = np.minimum(cap[:, j], np.sqrt(cap[:, j + 1] ** 2 + 2.0 * DS))
    return xy, heading, cap, np.array([r[1] for r in res])


def vehicle_paths(scene: Scene) -> tuple[PathSet, dict[tuple[int, int, int], int]]:
    """All vehicle paths and a lookup ``(arm, move, lane_idx) -> path id``.

    ``lane_idx`` indexes ``scene.motor_lanes`` then the bike lane (last).
    Lane keys: entry ``arm*4 + lane_idx``, exit ``16 + arm*4 + lane_idx``.
    """
    offs = list(scene.motor_lanes) + ([scene.bike_lane] if scene.bike_lane is not None else [])
    polys, rows, lookup = [], [], {}
    nm = len(scene.motor_lanes)
    for arm in range(4):
        for move, (dj, _) in MOVES.items():
            for li, off in enumerate(offs):
                is_bike = scene.bike_lane is not None and li == nm
                if not is_bike and move in (1, UTURN) and li != 0:
                    continue
                if not is_bike and move == RIGHT and li != nm - 1:
                    continue
                lo = li if (move == STRAIGHT or is_bike) else (0 if move != RIGHT else nm - 1)
                j = (arm + dj) % 4
                d_in, d_out = -scene.u(arm), scene.u(j)
                p0 = scene.point(arm, scene.arm_length, off)
                p1 = scene.point(arm, scene.stop_line, off)
                q0 = scene.point(j, scene.stop_line, -offs[lo])
                q1 = scene.point(j, scene.arm_length, -offs[lo])
                chord = np.linalg.norm(q0 - p1)
                k = 0.8 * chord if move == UTURN else 0.42 * chord
                conn = _bezier(p1, p1 + d_in * k, q0 - d_out * k, q0)
                seg_in = np.linspace(p0, p1, 60)
                seg_out = np.linspace(q0, q1, 60)
                polys.append(np.concatenate([seg_in, conn[1:], seg_out[1:]]))
                conn_len = float(np.hypot(*np.diff(conn, axis=0).T).sum())
                s_stop = scene.arm_length - scene.stop_line
                rows.append((arm, move, arm * 4 + li, 16 + j * 4 + lo, s_stop, s_stop + conn_len))
                lookup[(arm, move, li)] = len(rows) - 1
    xy, heading, cap, length = _pack(polys)
    r = np.array(rows, dtype=float)
    ps = PathSet(
        xy, heading, cap, length, r[:, 4], r[:, 5], r[:, 0].astype(int), r[:, 1].astype(int),
        r[:, 2].astype(int), r[:, 3].astype(int), np.zeros(len(rows), dtype=bool),
    )
    return ps, lookup


def pedestrian_paths(scene: Scene, walk: float = 28.0) -> PathSet:
    """Crosswalk paths (arm, side: 8) followed by mid-block jaywalking paths (8).

    A crosswalk path walks ``walk`` m along a sidewalk to the crosswalk of its
    arm, crosses, and walks away along the far sidewalk; ``s_stop`` is where
    the crossing starts. Jaywalking paths cross the arm diagonally mid-block.
    """
    polys, rows = [], []
    sw, cw = scene.sidewalk, scene.crosswalk
    for jay in (False, True):
        for arm in range(4):
            for side in (1.0, -1.0):
                if not jay:
                    a0 = a1 = cw
                else:
                    a0 = scene.stop_line + 8.0 + (4.0 if side > 0 else 12.0)
                    a1 = a0 + 6.0 * side
                pts = np.array(
                    [
                        scene.point(arm, a0 + walk, side * sw),
                        scene.point(arm, a0, side * sw),
                        scene.point(arm, a1, -side * sw),
                        scene.point(arm, a1 + walk, -side * sw),
                    ]
                )
                polys.append(_rounded(pts, 2.0))
                rows.append((arm, walk - 2.0, jay))
    xy, heading, cap, length = _pack(polys)
    n = len(rows)
    arm = np.array([r[0] for r in rows])
    return PathSet(
        xy, heading, cap, length, np.array([r[1] for r in rows]), length.copy(), arm,
        np.full(n, -1), np.full(n, -1), np.full(n, -1), np.array([r[2] for r in rows]),
    )

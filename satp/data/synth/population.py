"""Who arrives when: agent types, their dimensions and driving parameters.

Rates are agents per minute for the whole intersection; the SinD defaults are
the Tianjin 8_2_1 record's class counts over its 20 minutes (car 268, truck 4,
bus 4, bicycle 131, motorcycle 171, tricycle 33, pedestrian 66).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from satp.data.synth.paths import PathSet
from satp.data.synth.scene import LEFT, RIGHT, STRAIGHT, UTURN, Scene

#: type -> (rate /min, length mean, sd, width mean, sd, v0 mean, sd (m/s),
#:          a_max, b_comf (m/s^2), T (s), s0 (m), kind: 0 motor 1 two-wheeler 2 pedestrian)
SIND_TYPES: dict[str, tuple] = {
    "car": (13.4, 4.55, 0.25, 1.80, 0.07, 10.5, 1.5, 2.0, 2.5, 1.3, 2.0, 0),
    "truck": (0.2, 6.5, 1.0, 2.1, 0.1, 8.5, 1.0, 1.2, 2.0, 1.6, 3.0, 0),
    "bus": (0.2, 10.5, 0.8, 2.5, 0.05, 8.0, 0.8, 1.0, 2.0, 1.8, 3.0, 0),
    "bicycle": (6.55, 1.62, 0.1, 0.68, 0.05, 4.3, 0.7, 1.0, 1.8, 0.9, 1.0, 1),
    "motorcycle": (8.55, 1.74, 0.12, 0.78, 0.06, 6.5, 1.2, 1.8, 2.5, 0.9, 1.0, 1),
    "tricycle": (1.65, 2.4, 0.2, 1.10, 0.08, 4.8, 0.8, 1.0, 1.8, 1.1, 1.2, 1),
    "pedestrian": (3.3, 0.5, 0.0, 0.5, 0.0, 1.35, 0.2, 0.8, 1.2, 0.5, 0.3, 2),
}

#: INTERACTION-like mix and speeds (higher), cyclists ride the outer lane.
INTERACTION_TYPES: dict[str, tuple] = {
    "car": (18.0, 4.7, 0.35, 1.85, 0.08, 13.5, 1.8, 2.5, 3.0, 1.2, 2.0, 0),
    "truck_bus": (1.0, 9.0, 2.0, 2.5, 0.1, 11.0, 1.2, 1.2, 2.0, 1.6, 3.0, 0),
    "bicycle": (1.2, 1.8, 0.1, 0.7, 0.05, 5.0, 0.8, 1.0, 1.8, 0.9, 1.0, 1),
    "pedestrian": (2.0, 0.5, 0.0, 0.5, 0.0, 1.4, 0.2, 0.8, 1.2, 0.5, 0.3, 2),
}

#: movement shares (straight, left, right, U-turn) for motor vehicles / two-wheelers
MOVE_P = {0: (0.46, 0.24, 0.28, 0.02), 1: (0.50, 0.17, 0.28, 0.05)}
ARM_P = (0.3, 0.2, 0.3, 0.2)


@dataclass
class Population:
    """Agents of one record, sorted by arrival time (N agents)."""

    type_name: np.ndarray  # (N,) str
    kind: np.ndarray  # (N,) 0 motor, 1 two-wheeler, 2 pedestrian
    t_arr: np.ndarray  # (N,) s
    path: np.ndarray  # (N,) path id (vehicle or pedestrian path set by kind)
    length: np.ndarray
    width: np.ndarray
    v0: np.ndarray
    a_max: np.ndarray
    b: np.ndarray
    T: np.ndarray
    s0: np.ndarray
    runner: np.ndarray  # (N,) bool, ignores red
    offset: np.ndarray  # (N,) constant lateral offset from the lane centre (m)
    wander: np.ndarray  # (N, 3) amplitude (m), angular frequency (rad/s), phase


def draw_population(
    rng: np.random.Generator,
    scene: Scene,
    vpaths: PathSet,
    lookup: dict,
    ppaths: PathSet,
    t0: float,
    t1: float,
    types: dict[str, tuple],
    density: float = 1.0,
    runner_share: float = 0.04,
    runner_share_2w: float = 0.5,
    jaywalker_share: float = 0.15,
) -> Population:
    """Poisson arrivals on ``[t0, t1)`` s for every type, with paths and parameters."""
    cols: dict[str, list] = {k: [] for k in Population.__dataclass_fields__}
    nm = len(scene.motor_lanes)
    has_bike = scene.bike_lane is not None
    for name, (rate, lm, ls, wm, wsd, vm, vs, am, bm, tm, s0, kind) in types.items():
        n = int(rng.poisson(rate * density * (t1 - t0) / 60.0))
        t = np.sort(rng.uniform(t0, t1, n))
        if kind == 2:
            jay = rng.random(n) < jaywalker_share
            path = rng.integers(0, 8, n) + 8 * jay
            runner = jay
            offset = rng.uniform(-1.2, 1.2, n)
            wander = np.stack([rng.uniform(0.05, 0.2, n), rng.uniform(0.3, 0.8, n), rng.uniform(0, 6.3, n)], 1)
        else:
            arm = rng.choice(4, n, p=ARM_P)
            move = rng.choice(4, n, p=MOVE_P[kind])
            if kind == 1 and has_bike:
                lane = np.full(n, nm)
            else:
                lane = np.where(move == RIGHT, nm - 1, np.where(move == STRAIGHT, rng.integers(0, nm, n), 0))
            path = np.array([lookup[(a, m, li)] for a, m, li in zip(arm, move, lane)], dtype=np.int64)
            runner = rng.random(n) < (runner_share_2w if kind == 1 else runner_share)
            offset = rng.normal(0.0, 0.15 if kind == 0 else 0.35, n)
            amp = 0.04 if kind == 0 else 0.25
            wander = np.stack([rng.uniform(0, amp, n), rng.uniform(0.2, 0.6, n), rng.uniform(0, 6.3, n)], 1)
        cols["type_name"].append(np.full(n, name, dtype=object))
        cols["kind"].append(np.full(n, kind))
        cols["t_arr"].append(t)
        cols["path"].append(path.astype(np.int64))
        cols["length"].append(np.maximum(rng.normal(lm, ls, n), 0.6 * lm))
        cols["width"].append(np.maximum(rng.normal(wm, wsd, n), 0.6 * wm))
        cols["v0"].append(np.clip(rng.normal(vm, vs, n), 0.5 * vm, 1.6 * vm))
        cols["a_max"].append(am * rng.uniform(0.8, 1.2, n) * np.where(runner & (kind != 2), 1.4, 1.0))
        cols["b"].append(bm * rng.uniform(0.8, 1.2, n))
        cols["T"].append(tm * rng.uniform(0.8, 1.2, n))
        cols["s0"].append(np.full(n, s0))
        cols["runner"].append(runner)
        cols["offset"].append(offset)
        cols["wander"].append(wander)
    out = {k: np.concatenate(v) for k, v in cols.items()}
    order = np.argsort(out["t_arr"], kind="stable")
    return Population(**{k: v[order] for k, v in out.items()})


__all__ = ["Population", "draw_population", "SIND_TYPES", "INTERACTION_TYPES", "LEFT", "UTURN"]

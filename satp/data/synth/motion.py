"""Time-stepped simulation of all agents of one record (vectorised over agents).

Each step updates every active agent at once with numpy: an intelligent
driver model (IDM) acceleration towards a curvature-limited desired speed,
interaction terms from the leader in the same entry or exit lane and from the
stop line while the agent's light is red (or yellow and stoppable), then
bounded acceleration and jerk and a hard no-overlap clamp. Red-light runners
ignore the light but creep towards the stop line under red; pedestrians wait
at the kerb until their walk phase, jaywalkers do not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from satp.data.synth.paths import PathSet
from satp.data.synth.population import Population
from satp.data.synth.scene import RIGHT, Scene

J_UP, J_DOWN, B_MAX = 4.0, 10.0, 6.0  # jerk (m/s^3) and deceleration (m/s^2) bounds


@dataclass
class SimRows:
    """Recorded states, one row per (agent, step), steps k >= 0 (t = k * dt)."""

    agent: np.ndarray  # (R,) index into the population
    k: np.ndarray  # (R,) step
    s: np.ndarray  # (R,) arc length on the path (m)
    v: np.ndarray  # (R,) speed (m/s)
    cross_k: np.ndarray  # (N,) step the front crossed the stop line / kerb (-1 never, -2 before k0)
    cross_light: np.ndarray  # (N,) light state then (0 red, 1 green, 3 yellow, -1 none)


def _leaders(key: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sorted order and, per sorted element, whether the next one has the same key."""
    order = np.lexsort((pos, key))
    ks = key[order]
    same = np.zeros(len(order), dtype=bool)
    same[:-1] = ks[1:] == ks[:-1]
    return order, same


def simulate(
    pop: Population,
    paths: PathSet,
    scene: Scene,
    dt: float,
    k0: int,
    k1: int,
    follow: bool,
    progress=None,
) -> SimRows:
    """Simulate steps ``k0 .. k1-1`` (t = k * dt s) and record steps ``k >= 0``."""
    n = len(pop.t_arr)
    status = np.zeros(n, dtype=np.int8)
    s = np.zeros(n)
    v = np.zeros(n)
    a = np.zeros(n)
    cross_k = np.full(n, -1, dtype=np.int64)
    cross_light = np.full(n, -1, dtype=np.int64)
    P_all = pop.path
    arm_all = paths.arm[P_all]
    stop_all = paths.s_stop[P_all]
    exit_all = paths.s_exit[P_all]
    len_all = paths.length[P_all]
    lin_all, lout_all = paths.lane_in[P_all], paths.lane_out[P_all]
    obeys = ~pop.runner & (paths.move[P_all] != RIGHT)
    alat = np.where(pop.kind == 2, 4.0, 0.9 * pop.b)
    vspawn = 0.85 * pop.v0
    rec: list[tuple] = []
    for k in range(k0, k1):
        t = k * dt
        ptr = int(np.searchsorted(pop.t_arr, t, side="right"))
        act = np.flatnonzero(status == 1)
        cand = np.flatnonzero(status[:ptr] == 0)
        if cand.size:
            if follow:
                lanes = lin_all[cand]
                _, first = np.unique(lanes, return_index=True)
                cand, lanes = cand[first], lanes[first]
                tail = np.full(64, np.inf)
                np.minimum.at(tail, lin_all[act], s[act] - 0.5 * pop.length[act])
                need = 0.5 * pop.length[cand] + pop.s0[cand] + vspawn[cand] * pop.T[cand]
                cand = cand[tail[lanes] > need]
            status[cand] = 1
            v[cand] = vspawn[cand]
            a[cand] = 0.0
            act = np.flatnonzero(status == 1)
        if act.size == 0:
            continue
        sa, va = s[act], v[act]
        L, P = pop.length[act], P_all[act]
        light_phase = np.array(scene.phase_state(t))
        if follow:
            light = light_phase[arm_all[act] % 2]
        else:
            light = (light_phase[(arm_all[act] + 1) % 2] == 1).astype(int)  # walk = 1
        vdes = np.minimum(pop.v0[act], np.sqrt(alat[act]) * paths.cap_at(P, sa))
        front_gap = stop_all[act] - sa - 0.5 * L
        before = front_gap > 0
        # runners creep towards the line under red
        creep = pop.runner[act] & before & (front_gap < 25.0) & (light != 1) & (paths.move[P] != RIGHT)
        vdes = np.where(creep, np.maximum(0.2 * pop.v0[act], 0.8), vdes)
        vdes = np.maximum(vdes, 0.3)
        sstar_sq = np.zeros(act.size)
        smax = np.full(act.size, np.inf)
        sq_ab = 2.0 * np.sqrt(pop.a_max[act] * pop.b[act])
        # stop line
        stop_here = obeys[act] & before & (light != 1)
        if follow:
            can_stop = front_gap > va**2 / (2.0 * pop.b[act]) - 0.5
            stop_here &= (light == 0) | can_stop
        if stop_here.any():
            g = np.maximum(front_gap, 0.05)
            ss = 0.5 + va * pop.T[act] * 0.5 + va * va / sq_ab
            sstar_sq = np.where(stop_here, (ss / g) ** 2, sstar_sq)
            smax = np.where(stop_here, sa + np.maximum(front_gap, 0.0), smax)
        if follow:
            on_in = sa < exit_all[act]
            on_out = sa >= stop_all[act]
            li = np.flatnonzero(on_in)
            lo = np.flatnonzero(on_out)
            ent = np.concatenate([li, lo])
            key = np.concatenate([lin_all[act[li]], lout_all[act[lo]]])
            pos = np.concatenate([sa[li], sa[lo] - exit_all[act[lo]]])
            order, same = _leaders(key, pos)
            f = ent[order[:-1][same[:-1]]]
            ldr_sorted = np.flatnonzero(same[:-1]) + 1
            ldr = ent[order[ldr_sorted]]
            pf, pl = pos[order[:-1][same[:-1]]], pos[order[ldr_sorted]]
            gap = pl - pf - 0.5 * (L[f] + L[ldr])
            g = np.maximum(gap, 0.05)
            ss = pop.s0[act[f]] + np.maximum(va[f] * pop.T[act[f]] + va[f] * (va[f] - va[ldr]) / sq_ab[f], 0.0)
            np.maximum.at(sstar_sq, f, (ss / g) ** 2)
            np.minimum.at(smax, f, sa[f] + np.maximum(gap - 0.3, 0.0))
        acc = pop.a_max[act] * (1.0 - (va / vdes) ** 4 - sstar_sq)
        acc = np.clip(acc, -B_MAX, pop.a_max[act])
        acc = np.clip(acc, a[act] - J_DOWN * dt, a[act] + J_UP * dt)
        vn = np.maximum(va + acc * dt, 0.0)
        sn = sa + 0.5 * (va + vn) * dt
        clamp = sn > smax
        if clamp.any():
            sn = np.where(clamp, np.maximum(sa, smax), sn)
            vn = np.where(clamp, np.minimum(vn, 2.0 * (sn - sa) / dt), vn)
        if k >= 0:
            rec.append((act, np.full(act.size, k), sa, va))
        crossed = before & (sn - stop_all[act] + 0.5 * L >= 0)
        if crossed.any():
            ci = act[crossed]
            cross_k[ci] = k if k >= 0 else -2
            cross_light[ci] = light[crossed]
        a[act] = (vn - va) / dt
        s[act], v[act] = sn, vn
        status[act[sn >= len_all[act]]] = 2
        if progress is not None and k % 200 == 0:
            progress.update(min(200, k1 - k))
    if rec:
        cols = [np.concatenate(c) for c in zip(*rec)]
    else:
        cols = [np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0)]
    return SimRows(cols[0], cols[1], cols[2], cols[3], cross_k, cross_light)

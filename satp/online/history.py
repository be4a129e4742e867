"""Per-track state of the online predictor: raw samples -> the run's grid -> one window's model arrays.

:class:`GridHistory` keeps, for every live track, its last raw sample and a
(3, T_h, A) ring of its last T_h grid positions and headings. When a frame's
time t passes grid time g = k / hz (k integer), the grid values at g come from
:func:`satp.data.resample.resample_step` (the offline resampler's arithmetic
in numpy, tested equal to :func:`~satp.data.resample.resample_frame`) on each
track's last raw sample before t and its sample in this frame, so online and
offline interpolate identically (linear, heading on the shorter
arc, no value across a gap > ``max_gap``, nothing before a track's first raw
sample). The grid frame g is closed at the first frame at or after it: a
track absent from that frame is absent at g (offline it would be
interpolated when it reappears within ``max_gap``; with tracks observed in
every raw frame the two agree exactly).

:meth:`GridHistory.window` builds the model's arrays for the latest grid
time with :func:`satp.data.windows.gather` (the windows builder's feature
code) on a :class:`satp.data.windows.DenseRecord` holding only the last
T_h grid frames. The slot choice for t0 (the V agents nearest the centre of
all agents present, ties by track_id) is :func:`satp.data.windows.choose_slots`,
the windows builder's own, called for one frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import polars as pl

from satp.contracts.agents import AGENT_GROUPS
from satp.data.resample import resample_step
from satp.data.windows import DenseRecord, choose_slots, gather, heading_values
from satp.online.frames import Frame

_GROUP_CODE = {g: i for i, g in enumerate(AGENT_GROUPS)}
_NO_AGENTS = pl.DataFrame()  # DenseRecord.agents: gather never reads it (one empty frame, built once)


def nearest_slots(x: np.ndarray, y: np.ndarray, max_agents: int) -> np.ndarray:
    """Agent indices (<= V,) of the slots at one frame: :func:`satp.data.windows.choose_slots` with F = 1.

    ``x``, ``y`` (A,) metres, NaN = absent, agents in track_id order (the order of ``densify``'s agent index).
    """
    ai = np.flatnonzero(~np.isnan(x))
    slots, _ = choose_slots(np.zeros(len(ai), dtype=np.int64), ai, x[ai], y[ai], 1, len(x), max_agents)
    return slots[0][slots[0] < len(x)]


@dataclass
class Window:
    """The model arrays of the latest grid time (one sample, V slots) and who is in which slot.

    arrays: :func:`satp.data.windows.gather`'s output with S = 1 and one unobserved future frame
    (features (1, 4, T_h, V) float32, hist_xy (1, 2, T_h, V) float64 m relative to
    origin, present (1, V), target (1, V) = whole history observed, origin (1, 2) m, group (1, V)).
    k: grid index (t0 = k / hz s); ids / agent_type / agent_group (V,) of the slots ('' when empty).
    """

    k: int
    arrays: dict
    ids: np.ndarray
    agent_type: np.ndarray
    agent_group: np.ndarray


class GridHistory:
    """Raw samples in, grid history out (see the module docstring).

    Args:
        hz: grid rate (Hz); history: T_h grid frames kept (t0 included);
        max_agents: V slots; max_gap: longest raw gap (s) interpolated across.
    """

    def __init__(self, hz: float, history: int, max_agents: int, max_gap: float = 0.5):
        self.hz, self.H, self.V, self.max_gap = float(hz), int(history), int(max_agents), float(max_gap)
        self.reset()

    def reset(self) -> None:
        """Forget every track."""
        self.t = -np.inf  # time (s) of the last frame
        self.k = None  # last closed grid index
        self.last: Frame | None = None  # last raw sample of every live track, sorted by id
        self.ids = np.zeros(0, dtype=str)  # tracks of the ring, sorted
        self.xyh = np.full((3, self.H, 0), np.nan)
        self.atype = np.zeros(0, dtype=object)
        self.agroup = np.zeros(0, dtype=object)
        self.gcode = np.zeros(0, dtype=np.int8)  # AGENT_GROUPS index of agroup, kept beside it
        self._k_ring: int | None = None  # grid index of the ring's last frame

    # -- raw samples -------------------------------------------------------------------------
    def push(self, f: Frame) -> int | None:
        """Add one frame; returns the newest grid index closed by it (None when none was)."""
        if f.t <= self.t:
            raise ValueError(f"frame: t = {f.t:g} s is not after the previous frame's t = {self.t:g} s")
        k_hi = int(np.floor(f.t * self.hz))
        closed = None
        if self.k is None or k_hi > self.k:
            closed = self._close(f, k_hi)
        self._remember(f)
        self.t = f.t
        return closed

    def _grid(self, f: Frame, k_lo: int, k_hi: int) -> tuple[np.ndarray, np.ndarray, dict, np.ndarray, np.ndarray]:
        """Grid samples in [k_lo, k_hi] of the tracks of ``f`` from each one's last sample before ``f`` and its
        sample in ``f`` (:func:`satp.data.resample.resample_step`, the offline resampler's arithmetic).

        Returns (track index into ``f``, grid index k, values x, y, vx, vy, heading, agent_type, agent_group
        (labels of the earlier neighbour, as offline)), ordered by (track_id, k).
        """
        n = len(f)
        t_a = np.full(n, np.nan)
        a = {c: np.full(n, np.nan) for c in _VALUES}
        a_type, a_group = f.agent_type.copy(), f.agent_group.copy()
        old = self.last
        if old is not None and len(old):
            i = np.minimum(np.searchsorted(old.ids, f.ids), len(old) - 1)
            has = old.ids[i] == f.ids
            j = i[has]
            t_a[has] = old.row_times()[j]
            for c in _VALUES:
                a[c][has] = getattr(old, c)[j]
            a_type[has], a_group[has] = old.agent_type[j], old.agent_group[j]
        track, frame, v = resample_step(t_a, a, f.row_times(), {c: getattr(f, c) for c in _VALUES}, self.hz,
                                        self.max_gap, k_lo, k_hi)
        prev = v.pop("prev")
        atype = np.where(prev, a_type[track], f.agent_type[track])
        agroup = np.where(prev, a_group[track], f.agent_group[track])
        return track, frame, v, atype, agroup

    def _close(self, f: Frame, k_hi: int) -> int | None:
        k_lo = (self.k + 1) if self.k is not None else -(2 ** 62)
        track, frames, v, atype, agroup = self._grid(f, k_lo, k_hi)
        if self.k is None:
            if not len(frames):
                return None  # nothing on the grid yet (every track's first sample is after g)
            k_lo = int(frames.min())
        ids = f.ids[track]
        h = heading_values(v["heading"], v["vx"], v["vy"])
        for k in range(max(k_lo, k_hi - self.H + 1), k_hi + 1):  # older frames would leave the ring anyway
            self._advance(k)
            sel = frames == k
            if sel.any():
                self._write(ids[sel].astype(str), v["x"][sel], v["y"][sel], h[sel], atype[sel], agroup[sel])
        self.k = k_hi
        self._drop_empty()
        return k_hi

    def _remember(self, f: Frame) -> None:
        """Merge ``f`` into the last raw samples; forget tracks silent for longer than max_gap."""
        if self.last is None:
            self.last = f
            return
        old = self.last
        keep = ~np.isin(old.ids, f.ids, assume_unique=True) & (f.t - old.row_times() <= self.max_gap + 1e-9)
        if not keep.any():  # every remembered track is in f (or silent too long): f's rows, already sorted by id
            self.last = f
            return
        merged = {k: np.concatenate([getattr(old, k)[keep], getattr(f, k)]) for k in _ARR}
        tt = np.concatenate([old.row_times()[keep], f.row_times()])
        order = np.argsort(merged["ids"], kind="stable")
        self.last = Frame(**{k: v[order] for k, v in merged.items()}, t=f.t, times=tt[order])

    # -- the grid ring -----------------------------------------------------------------------
    def _advance(self, k: int) -> None:
        """Move the ring to grid frame k (older frames shift out; the new one starts unobserved)."""
        shift = self.H if self._k_ring is None else k - self._k_ring
        if shift >= self.H:
            self.xyh[:] = np.nan
        elif shift > 0:
            self.xyh[:, :-shift] = self.xyh[:, shift:]
            self.xyh[:, -shift:] = np.nan
        self._k_ring = k

    def _write(self, ids, x, y, h, atype, agroup) -> None:
        new = ~np.isin(ids, self.ids, assume_unique=True)
        if new.any():
            all_ids = np.concatenate([self.ids, ids[new]])
            order = np.argsort(all_ids, kind="stable")
            self.ids = all_ids[order]
            self.xyh = np.concatenate([self.xyh, np.full((3, self.H, int(new.sum())), np.nan)], axis=2)[:, :, order]
            self.atype = np.concatenate([self.atype, atype[new].astype(object)])[order]
            self.agroup = np.concatenate([self.agroup, agroup[new].astype(object)])[order]
            codes = np.array([_GROUP_CODE.get(g, _GROUP_CODE["unknown"]) for g in agroup[new]], dtype=np.int8)
            self.gcode = np.concatenate([self.gcode, codes])[order]
        col = np.searchsorted(self.ids, ids)
        self.xyh[0, -1, col], self.xyh[1, -1, col], self.xyh[2, -1, col] = x, y, h

    def _drop_empty(self) -> None:
        keep = ~np.isnan(self.xyh[0]).all(0)
        if not keep.all():
            self.ids, self.xyh = self.ids[keep], self.xyh[:, :, keep]
            self.atype, self.agroup, self.gcode = self.atype[keep], self.agroup[keep], self.gcode[keep]

    def window(self) -> Window | None:
        """The arrays of the window whose last history frame is the latest closed grid time (None: nobody there)."""
        if self._k_ring is None or self._k_ring != self.k:
            return None
        A = len(self.ids)
        slot_agents = nearest_slots(self.xyh[0, -1], self.xyh[1, -1], self.V)
        if len(slot_agents) == 0:
            return None
        xyh = np.full((3, self.H + 1, A + 1), np.nan)  # + the pad agent, + one unobserved future frame
        xyh[:, :self.H, :A] = self.xyh
        group = np.full(A + 1, -1, dtype=np.int8)
        group[:A] = self.gcode
        slots = np.full((self.H + 1, self.V), A, dtype=np.int64)
        slots[self.H - 1, :len(slot_agents)] = slot_agents
        n = np.zeros(self.H + 1, dtype=np.int64)
        n[self.H - 1] = int((~np.isnan(self.xyh[0, -1])).sum())
        d = DenseRecord("online", "online", "", self.hz, self.k - self.H + 1, xyh, _NO_AGENTS, group, slots,
                        n, np.maximum(n - self.V, 0))
        # gather needs >= 1 future frame: the padded one is unobserved, so ``target`` is all False here
        arrays = gather(d, np.array([self.H - 1], dtype=np.int64), self.H, 1, "full")
        ids = np.full(self.V, "", dtype=object)
        at, ag = ids.copy(), ids.copy()
        ids[:len(slot_agents)] = self.ids[slot_agents]
        at[:len(slot_agents)] = self.atype[slot_agents]
        ag[:len(slot_agents)] = self.agroup[slot_agents]
        return Window(self.k, arrays, ids, at, ag)


_VALUES = ("x", "y", "vx", "vy", "heading")
_ARR = ("ids", "agent_type", "agent_group", "x", "y", "vx", "vy", "heading", "length", "width")

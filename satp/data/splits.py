"""Train / val / calib / test splits: by record (default) or by time block (Sec. IV-A).

Splits
    ``train`` fits the models, ``val`` selects their checkpoints (both are
    :data:`TRAINING_SPLITS`: every trainer of this package learns from or
    selects on them), ``calib`` is held out from both training stages for
    conformal calibration and alarm thresholds (``satp calibrate``), ``test``
    is evaluated.

Record-level mode (``mode = "record"``, the default)
    A :class:`SplitSpec` assigns every ``(dataset, record)`` one split:

    1. an explicit ``records`` mapping ``{record: split}`` (key ``record`` or
       ``"dataset/record"``) wins; a key naming no record of the data is an
       error;
    2. datasets listed in ``test_only`` (e.g. ``["interaction"]``, the paper's
       distribution-shift set VA) go wholly to ``test``;
    3. every other dataset's records are sorted by id and cut in order into
       train, val, calib, test with the rounded ``fractions`` (per dataset or
       global; a split left out of a ``fractions`` table gets 0), every split
       with a positive fraction at least one record when there are enough.
       The default 0.6 / 0.1 / 0.1 / 0.2 keeps the paper's SinD split for 23
       records, 16 train+val (14 + 2) and 7 held out, of which 2 are calib and
       5 test; 10 records (``satp synth sind``'s default) give 6 / 1 / 1 / 2,
       so the defaults chain into a runnable pipeline (train, val, calib, test
       all non-empty).

    Because whole records are assigned, no sample of a record can leak into
    another split.

Time-block mode (``mode = "time_block"``)
    For data with only one or two records. Every record that rule 1 or 2 does
    not place whole is cut into contiguous blocks of ``block_s`` seconds
    (``floor(duration / block_s)`` blocks, at least one; the last block takes
    the remainder) and the blocks are assigned to the splits with the
    ``fractions``:

    - ``order = "interleave"`` (default): the blocks of a dataset (records in
      sorted order, then time) are dealt out so the running count of every
      split follows its fraction (block ``j`` goes to the split with the
      largest ``fraction * (j + 1) - count``; ties in the order train, val,
      calib, test): each split sees every part of the recordings (traffic-light
      cycles, densities);
    - ``order = "sequential"``: the dataset's blocks are cut in order like
      records (train first, then val, calib, test).

    A window (frames t0 - history + 1 ... t0 + future) belongs to a split when
    all its frames lie in blocks of that split. Where consecutive blocks have
    different splits, the first ``gap`` frames of the later block are used by
    no window (default and minimum: one window length, history + future
    frames; ``gap_s`` seconds to widen it), so windows of different splits are
    at least one window length apart and no window straddles two splits.
    Windows lost to gaps are counted in the build report (``gap_dropped``).

A file (``--splits FILE``) is TOML or JSON, e.g.::

    test_only = ["interaction"]
    [fractions]            # or [fractions.sind] per dataset
    train = 0.6
    val = 0.1
    calib = 0.1
    test = 0.2
    [records]
    "8_2_1" = "test"
    "8_3_1" = "calib"

and a time-block split of one or two long recordings::

    mode = "time_block"
    block_s = 60.0         # seconds per block
    order = "interleave"   # or "sequential"
    fractions = { train = 0.6, val = 0.1, calib = 0.1, test = 0.2 }
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

SPLITS = ("train", "val", "calib", "test")
#: Splits the trainers of this package fit on (train) or select checkpoints on (val).
TRAINING_SPLITS = ("train", "val")
DEFAULT_FRACTIONS = {"train": 0.6, "val": 0.1, "calib": 0.1, "test": 0.2}
MODES = ("record", "time_block")
ORDERS = ("interleave", "sequential")
DEFAULT_BLOCK_S = 60.0
_KEYS = ("records", "fractions", "test_only", "mode", "block_s", "gap_s", "order")


def _check_fractions(fr: dict[str, float], where: str) -> dict[str, float]:
    bad = set(fr) - set(SPLITS)
    if bad:
        raise ValueError(f"{where}: unknown split name(s) {sorted(bad)}; expected {list(SPLITS)}")
    out = {s: float(fr.get(s, 0.0)) for s in SPLITS}
    if any(v < 0 for v in out.values()) or abs(sum(out.values()) - 1.0) > 1e-6:
        raise ValueError(f"{where}: fractions must be >= 0 and sum to 1, got {out}")
    return out


def _cut_counts(fr: dict[str, float], n: int) -> dict[str, int]:
    """Items per split when ``n`` ordered items are cut train, val, calib, test (test, calib, val rounded).

    Every split with a positive fraction gets at least one item when there are enough items for all
    of them (each one missing takes an item from the largest split): 5 records at the default 0.6 /
    0.1 / 0.1 / 0.2 give 2 / 1 / 1 / 1, not an empty val and calib split.
    """
    n_test = int(round(fr["test"] * n))
    n_calib = min(int(round(fr["calib"] * n)), n - n_test)
    n_val = min(int(round(fr["val"] * n)), n - n_test - n_calib)
    c = {"train": n - n_test - n_calib - n_val, "val": n_val, "calib": n_calib, "test": n_test}
    wanted = [s for s in SPLITS if fr[s] > 0]
    if n >= len(wanted):
        for s in wanted:
            if c[s] == 0:
                donor = max(wanted, key=lambda d: (c[d], d == "train"))
                c[donor] -= 1
                c[s] += 1
    return c


def _sequential(fr: dict[str, float], n: int) -> list[str]:
    c = _cut_counts(fr, n)
    return [s for s in SPLITS for _ in range(c[s])]


def _interleave(fr: dict[str, float], n: int) -> list[str]:
    """Largest-deficit dealing: item j goes to argmax_s fr_s (j + 1) - count_s (ties: SPLITS order)."""
    w = np.array([fr[s] for s in SPLITS])
    cnt = np.zeros(len(SPLITS))
    out = []
    for j in range(n):  # one step per block (tens to hundreds), not per row
        k = int(np.argmax(np.where(w > 0, w * (j + 1) - cnt, -np.inf)))
        cnt[k] += 1
        out.append(SPLITS[k])
    return out


@dataclass(frozen=True)
class Block:
    """A time block of a record: frames ``[start, stop)`` from the record's first frame."""

    dataset: str
    record: str
    index: int
    start: int
    stop: int
    split: str


@dataclass
class SplitPlan:
    """Where every record's windows go: a whole-record split, or time blocks (see the module docstring).

    Attributes:
        records: ``{(dataset, record): split}`` for whole records, ``"time_block"`` for blocked ones.
        blocks: ``{(dataset, record): [Block, ...]}`` of the blocked records.
        gap: frames at the start of a block that follows a block of another split, used by no window.
        hz: grid rate (Hz) the frames refer to.
        frame0: ``{(dataset, record): first frame}`` (grid index) of each record.
    """

    records: dict[tuple[str, str], str]
    blocks: dict[tuple[str, str], list[Block]]
    gap: int
    hz: float
    frame0: dict[tuple[str, str], int]

    def window_splits(self, dataset: str, record: str, fr0: np.ndarray, history: int, future: int) -> np.ndarray:
        """Split name of each window with t0 frame ``fr0`` (from the record's first frame), ``""`` = dropped.

        A window spans frames ``fr0 - history + 1 .. fr0 + future``; in a blocked record it is dropped when
        those frames cross a change of split or touch a gap.
        """
        fr0 = np.asarray(fr0, dtype=np.int64)
        key = (dataset, record)
        whole = self.records[key]
        if whole != "time_block":
            return np.full(len(fr0), whole, dtype=object)
        blocks = self.blocks[key]
        n = max(b.stop for b in blocks)
        code = np.empty(n, dtype=np.int64)
        forbidden = np.zeros(n, dtype=bool)
        for i, b in enumerate(blocks):  # per block, not per row
            code[b.start:b.stop] = SPLITS.index(b.split)
            if i and blocks[i - 1].split != b.split:
                forbidden[b.start:min(b.start + self.gap, n)] = True
        changes = np.r_[0, np.cumsum(code[1:] != code[:-1])]
        cf = np.r_[0, np.cumsum(forbidden)]
        a, e = fr0 - history + 1, fr0 + future
        if len(fr0) and (a.min() < 0 or e.max() >= n):
            raise ValueError(f"{dataset}/{record}: window frames outside the record's {n} frames")
        ok = (changes[a] == changes[e]) & (cf[e + 1] - cf[a] == 0)
        names = np.array(SPLITS, dtype=object)[code[np.clip(a, 0, n - 1)]] if len(fr0) else np.zeros(0, dtype=object)
        return np.where(ok, names, "").astype(object)

    def block_table(self) -> list[dict[str, Any]]:
        """The blocks as JSON rows (seconds on the record's clock: t = frame / hz)."""
        out = []
        for (ds, rec), blocks in sorted(self.blocks.items()):
            f0 = self.frame0[(ds, rec)]
            for b in blocks:
                out.append({"dataset": ds, "record": rec, "block": b.index, "split": b.split,
                            "start_s": (f0 + b.start) / self.hz, "end_s": (f0 + b.stop) / self.hz})
        return out


def overlaps_splits(meta: dict, dataset: str, record: str, t_lo, t_hi, splits: Iterable[str]) -> np.ndarray:
    """Which windows spanning ``[t_lo, t_hi]`` seconds (M,) of one record overlap ``splits`` under a *recorded*
    plan (a windows ``meta.json``: ``assignment`` and, for time blocks, ``blocks``); (M,) bool.

    A record the plan does not know overlaps nothing. Used by ``satp calibrate`` to check that the rows
    it calibrates on were in no split a trainer learned from (the plan recorded when it trained).
    """
    t_lo, t_hi = np.asarray(t_lo, dtype=np.float64), np.asarray(t_hi, dtype=np.float64)
    splits = set(splits)
    whole = (meta.get("assignment") or {}).get(f"{dataset}/{record}")
    if whole != "time_block":
        return np.full(t_lo.shape, whole in splits)
    hit = np.zeros(t_lo.shape, dtype=bool)
    for b in meta.get("blocks", []):  # per block, not per row
        if b["dataset"] == dataset and b["record"] == record and b["split"] in splits:
            hit |= (t_lo < b["end_s"]) & (t_hi >= b["start_s"])
    return hit


@dataclass(frozen=True)
class SplitSpec:
    """Split rule (see the module docstring).

    Attributes:
        records: explicit ``{record or "dataset/record": split}``; overrides the rule (whole records).
        fractions: ``{train, val, calib, test}`` fractions for every dataset, or
            ``{dataset: {...}}`` per dataset (missing datasets use
            :data:`DEFAULT_FRACTIONS`; a missing split is 0).
        test_only: datasets whose records are all ``test``.
        mode: ``"record"`` (default) or ``"time_block"``.
        block_s: time-block length, seconds (time_block mode).
        gap_s: gap between blocks of different splits, seconds; None = one window length
            (history + future frames), the minimum.
        order: ``"interleave"`` (default) or ``"sequential"`` block assignment (time_block mode).
    """

    records: dict[str, str] = field(default_factory=dict)
    fractions: dict[str, Any] = field(default_factory=lambda: dict(DEFAULT_FRACTIONS))
    test_only: tuple[str, ...] = ("interaction",)
    mode: str = "record"
    block_s: float = DEFAULT_BLOCK_S
    gap_s: float | None = None
    order: str = "interleave"

    def __post_init__(self):
        for k, v in self.records.items():
            if v not in SPLITS:
                raise ValueError(f"splits.records[{k!r}] = {v!r}: split must be one of {list(SPLITS)}")
        object.__setattr__(self, "test_only", tuple(self.test_only))
        if self.mode not in MODES:
            raise ValueError(f"splits.mode = {self.mode!r}: expected one of {list(MODES)}")
        if self.order not in ORDERS:
            raise ValueError(f"splits.order = {self.order!r}: expected one of {list(ORDERS)}")
        if not (isinstance(self.block_s, (int, float)) and math.isfinite(self.block_s) and self.block_s > 0):
            raise ValueError(f"splits.block_s = {self.block_s!r}: expected a number of seconds > 0")
        if self.gap_s is not None and not (math.isfinite(float(self.gap_s)) and float(self.gap_s) >= 0):
            raise ValueError(f"splits.gap_s = {self.gap_s!r}: expected seconds >= 0")

    @classmethod
    def from_obj(cls, obj: SplitSpec | dict | str | Path | None) -> SplitSpec:
        """A spec from a SplitSpec, a dict (keys of the module docstring), a file, or None (defaults)."""
        if obj is None:
            return cls()
        if isinstance(obj, SplitSpec):
            return obj
        if isinstance(obj, (str, Path)):
            return cls.from_file(obj)
        unknown = set(obj) - set(_KEYS)
        if unknown:
            raise ValueError(f"splits: unknown key(s) {sorted(unknown)}; expected {', '.join(_KEYS)}")
        kw: dict[str, Any] = {}
        if "records" in obj:
            kw["records"] = {str(k): str(v) for k, v in obj["records"].items()}
        if "fractions" in obj:
            kw["fractions"] = dict(obj["fractions"])
        if "test_only" in obj:
            kw["test_only"] = tuple(obj["test_only"])
        for k in ("mode", "order"):
            if k in obj:
                kw[k] = str(obj[k])
        for k in ("block_s", "gap_s"):
            if k in obj and obj[k] is not None:
                try:
                    kw[k] = float(obj[k])
                except (TypeError, ValueError):
                    raise ValueError(f"splits.{k} = {obj[k]!r}: expected a number of seconds") from None
        return cls(**kw)

    @classmethod
    def from_file(cls, path: str | Path) -> SplitSpec:
        """Read a TOML (``.toml``) or JSON file."""
        path = Path(path)
        text = path.read_text()
        try:
            obj = tomllib.loads(text) if path.suffix.lower() == ".toml" else json.loads(text)
        except (tomllib.TOMLDecodeError, ValueError) as e:
            raise ValueError(f"{path}: cannot parse split config: {e}") from e
        try:
            return cls.from_obj(obj)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from e

    def fractions_for(self, dataset: str) -> dict[str, float]:
        fr = self.fractions
        if fr and all(isinstance(v, dict) for v in fr.values()):
            return _check_fractions(fr.get(dataset, DEFAULT_FRACTIONS), f"splits.fractions.{dataset}")
        return _check_fractions(fr, "splits.fractions")

    def _check_known(self, records: list[tuple[str, str]]) -> None:
        names = {r for _, r in records}
        full = {f"{d}/{r}" for d, r in records}
        bad = sorted(k for k in self.records if k not in names and k not in full)
        if bad:
            raise ValueError(f"splits.records: unknown record(s) {bad}; the data has {sorted(full)}")

    def _whole(self, records: list[tuple[str, str]]) -> tuple[dict[tuple[str, str], str], dict[str, list[str]]]:
        """Records placed whole by rules 1-2, and the rest per dataset (sorted)."""
        self._check_known(records)
        out: dict[tuple[str, str], str] = {}
        by_ds: dict[str, list[str]] = {}
        for ds, rec in records:
            explicit = self.records.get(f"{ds}/{rec}", self.records.get(rec))
            if explicit is not None:
                out[(ds, rec)] = explicit
            elif ds in self.test_only:
                out[(ds, rec)] = "test"
            else:
                by_ds.setdefault(ds, []).append(rec)
        return out, by_ds

    def assign(self, records: Iterable[tuple[str, str]]) -> dict[tuple[str, str], str]:
        """Map each ``(dataset, record)`` to its split (deterministic; ``"time_block"`` for blocked records).

        Raises ValueError when ``records`` names a record the data does not have.
        """
        records = sorted(set(records))
        out, by_ds = self._whole(records)
        for ds, recs in by_ds.items():
            fr = self.fractions_for(ds)
            if self.mode == "time_block":
                out.update({(ds, r): "time_block" for r in recs})
            else:
                out.update({(ds, r): s for r, s in zip(recs, _sequential(fr, len(recs)))})
        return out

    def gap_frames(self, hz: float, window: int) -> int:
        """Gap in frames: one window length (``window`` = history + future frames) or ``gap_s``, if longer."""
        if self.gap_s is None:
            return int(window)
        return max(int(window), int(math.ceil(float(self.gap_s) * hz - 1e-9)))

    def plan(self, records: Iterable[tuple[str, str, int, int]], hz: float, window: int) -> SplitPlan:
        """The split plan of ``(dataset, record, first frame, n_frames)`` records on an ``hz`` grid.

        ``window`` = history + future frames (the minimum gap).
        """
        recs = sorted({(d, r): (int(f0), int(n)) for d, r, f0, n in records}.items())
        frames = dict(recs)
        assignment = self.assign(k for k, _ in recs)
        blocks: dict[tuple[str, str], list[Block]] = {}
        if self.mode == "time_block":
            bf = max(1, int(round(self.block_s * hz)))
            by_ds: dict[str, list[tuple[str, int, int, int]]] = {}
            for (ds, rec), (_, n) in recs:
                if assignment[(ds, rec)] != "time_block":
                    continue
                nb = max(1, n // bf)
                for i in range(nb):
                    by_ds.setdefault(ds, []).append((rec, i, i * bf, n if i == nb - 1 else (i + 1) * bf))
            for ds, items in by_ds.items():
                fr = self.fractions_for(ds)
                names = _interleave(fr, len(items)) if self.order == "interleave" else _sequential(fr, len(items))
                for (rec, i, a, b), s in zip(items, names):
                    blocks.setdefault((ds, rec), []).append(Block(ds, rec, i, a, b, s))
        return SplitPlan(assignment, blocks, self.gap_frames(hz, window), float(hz),
                         {k: v[0] for k, v in frames.items()})

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"records": dict(self.records), "fractions": self.fractions,
                             "test_only": list(self.test_only)}
        if self.mode != "record":
            d.update(mode=self.mode, block_s=self.block_s, gap_s=self.gap_s, order=self.order)
        return d

"""Window samples from the 2 Hz tracks: the model inputs and targets (Sec. III-A, Fig. 2).

``build_windows(DATA_DIR)`` reads ``DATA_DIR/tracks_2hz/dataset=<d>/record=<r>/
part-0.parquet`` (schema ``tracks``, ``frame`` = grid index k, ``t = k / hz``)
and writes ``DATA_DIR/windows/`` in the format of :mod:`satp.contracts.window_store`.

Samples. One sample per record and current frame t0 (every ``stride`` frames)
whose whole window lies inside the record's time span: history frames
t0 - (history-1)/hz ... t0 (6 frames = 2.5 s back at 2 Hz), future frames
t0 + 1/hz ... t0 + future/hz (0.5 ... 3.0 s). A record spanning fewer than
history + future frames gives no sample (counted in the build report); a t0
at which no agent is observed gives no sample (counted). Every agent observed
at t0 gets a slot; when more than V = ``max_agents`` are, the V nearest the
scene centre (mean position of all agents observed at t0) are kept, slots
ordered by that distance (ties by sorted track_id), the rest counted per sample
(``n_dropped``) and in the report.

Splits. Every sample gets the split of its record (record-level, the default)
or of the time block its whole window lies in (``mode = "time_block"``; windows
crossing a change of split or its gap of one window length are dropped and
counted as ``gap_dropped``): see :mod:`satp.data.splits`. Splits are train, val,
calib (held out from both training stages, for ``satp calibrate``) and test.
An empty train or val split is refused (``require_splits``).

Reference. ``origin`` = mean position of the *kept* agents at t0, world metres;
positions are stored relative to it (world = origin + relative). Translation
only, no rotation: a scene holds many agents with different headings, so no
single rotation is "canonical" for all of them; translation already removes the
dataset-specific coordinate offsets (SinD and INTERACTION maps have origins
hundreds of metres apart), headings stay in the world frame so the heading
channel and the positions agree, and mapping back is one addition.

Targets (``target_policy``): ``"full"`` (default) = observed at all history
and all future frames; ``"t0"`` = observed at t0 and at least one future frame
(the unobserved future frames stay masked in ``fut_mask``). Missing positions
are never filled in: they are 0 with mask 0.

Graph. Not stored (S x 3 x 120 x 120 float32 would be 7 GB for SinD's
~41,000 samples): :func:`satp.contracts.graph.fixed_graph` rebuilds it
deterministically from ``hist_xy[:, :, -1]`` and ``present`` with
``neighbor_radius`` / ``max_hop`` from ``meta.json`` (translation does not
change distances, so relative positions give the world-frame graph). Default radius :data:`DEFAULT_NEIGHBOR_RADIUS` = 20 m:
GRIP/GRIP++ used 10 m on ApolloScape urban traffic, where interacting agents
are in adjacent lanes; at a signalized intersection the agents that matter
(a turning car and the oncoming traffic or a crossing pedestrian) are one
conflict zone apart, 15-25 m at SinD's ~40 m wide junction, and a vehicle at
8-10 m/s covers 25-30 m in the 3 s horizon. 20 m with ``max_hop`` = 2 reaches
40 m, the junction's width, while a 10 m radius would leave most vehicles
isolated.

Implementation. Record by record (memory bounded): the record's long table is
pivoted into a dense (3, F frames, A agents + 1 pad) float64 array (x, y,
heading; NaN = unobserved; 1800 x 600 -> 26 MB for a 15 min SinD record),
the slots of every frame are chosen at once (lexsort by frame, distance,
track), the N occupied (sample, slot) pairs of all windows are gathered with
one flat fancy index as (C, T, N) arrays and scattered into the (S, C, T, V)
outputs, which are appended to the ``.npy`` files sequentially (header first,
shape known from a cheap counting pass over the frame column), so memory is
one record's arrays plus the index table, whatever the load. No Python loop
over rows, frames or samples.

Scale-out. ``backend`` / ``workers`` (default ``"local"``, 1: the loop above,
in this process) compute the records' windows in worker processes
(:func:`satp.parallel.map_records`): each task writes its record's arrays as
``.npy`` shards into the staging folder (sample ids are known from the
counting pass), and this process appends the shards in record order and
deletes them, so the output is byte-identical to the serial build (disk: the
shards of all records at once, memory: one record's arrays).
"""

from __future__ import annotations

import functools

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from satp.contracts.layout import DataLayout
from satp.contracts import schemas
from satp.console import progress
from satp.contracts.agents import AGENT_GROUPS
from satp.io import atomic_path, make_manifest, manifest_matches, read_json, tree_hash, write_json, write_parquet
from satp.data.splits import SPLITS, TRAINING_SPLITS, SplitPlan, SplitSpec
from satp.contracts.tables import partition_values
from satp.contracts.window_store import ARRAYS, CHANNELS, DTYPES
from satp.parallel import check_backend, is_serial, map_records

DEFAULT_NEIGHBOR_RADIUS = 20.0
TARGET_POLICIES = ("full", "t0")
_COLS = ["location", "track_id", "agent_type", "agent_group", "frame", "t", "x", "y", "vx", "vy", "heading"]


@dataclass
class DenseRecord:
    """One record pivoted to dense (frame x agent) arrays; agent A (the last) is an empty padding agent.

    Attributes (A agents, F frames from ``frame0``):
        xyh: (3, F, A + 1) float64: x, y (metres), heading (rad); NaN where unobserved.
        agents: (A rows) track_id, agent_type, agent_group, in agent-index order.
        group: (A + 1,) int8 index into AGENT_GROUPS (-1 for the pad agent).
        slots: (F, V) int64 agent index per slot (A = empty); n_present, n_dropped: (F,).
    """

    dataset: str
    record: str
    location: str
    hz: float
    frame0: int
    xyh: np.ndarray
    agents: pl.DataFrame
    group: np.ndarray
    slots: np.ndarray
    n_present: np.ndarray
    n_dropped: np.ndarray

    @property
    def n_frames(self) -> int:
        return self.xyh.shape[1]

    @property
    def n_agents(self) -> int:
        return self.xyh.shape[2] - 1


def record_files(data_dir: str | Path) -> list[tuple[str, str, Path]]:
    """``(dataset, record, path)`` of every ``tracks_2hz`` partition, sorted."""
    root = DataLayout(data_dir).tracks_2hz
    files = sorted(root.glob("dataset=*/record=*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"{root}: no dataset=<d>/record=<r>/*.parquet files; run the resampler first")
    out: dict[tuple[str, str], Path] = {}
    for f in files:
        ds, rec = partition_values(f.parent, root).values()  # decoded folder values (satp.contracts.tables)
        if (ds, rec) in out:
            raise ValueError(f"{f}: more than one parquet file for dataset={ds} record={rec}")
        out[(ds, rec)] = f
    return [(d, r, p) for (d, r), p in sorted(out.items())]


def read_record(path: Path) -> pl.DataFrame:
    """Read one record's 2 Hz tracks, validated against the ``tracks`` schema (partition cols excluded)."""
    df = pl.read_parquet(path)
    schemas.load("tracks").validate(df, source=str(path), exclude_partitions=True)
    return df.select(_COLS)


def infer_hz(df: pl.DataFrame, path: Path | str = "<table>") -> float:
    """The grid rate from ``t = frame / hz``; raises naming the rows that disagree."""
    f, t = df["frame"].to_numpy(), df["t"].to_numpy()
    nz = t != 0
    if not nz.any():
        return 2.0
    hz = float(np.median(f[nz] / t[nz]))
    bad = np.flatnonzero(np.abs(t * hz - f) > 1e-6 * np.maximum(1.0, np.abs(f)))
    if len(bad):
        raise ValueError(f"{path}: rows {bad[:5].tolist()}: column 't' is not frame / {hz:g} Hz")
    return round(hz, 9)


def heading_expr() -> pl.Expr:
    """The model's heading (rad, wrapped): the heading column, else the velocity's direction, else 0."""
    h = pl.col("heading")
    vel = pl.arctan2(pl.col("vy"), pl.col("vx"))
    raw = (
        pl.when(h.is_not_null() & h.is_not_nan()).then(h)
        .when(pl.col("vx").is_not_null() & pl.col("vy").is_not_null() & vel.is_not_nan()).then(vel)
        .otherwise(0.0)
    )
    return pl.arctan2(raw.sin(), raw.cos())  # wrapped to [-pi, pi]


def heading_values(heading: np.ndarray, vx: np.ndarray, vy: np.ndarray) -> np.ndarray:
    """:func:`heading_expr` on numpy arrays (NaN = unknown; tested equal)."""
    vel = np.arctan2(vy, vx)
    raw = np.where(~np.isnan(heading), heading, np.where(~np.isnan(vel), vel, 0.0))
    return np.arctan2(np.sin(raw), np.cos(raw))


def densify(
    df: pl.DataFrame, dataset: str, record: str, max_agents: int, hz: float, source: str | Path = "<table>"
) -> DenseRecord:
    """Pivot a record's long table into the dense (3, F, A+1) array and choose the slots of every frame.

    Raises ValueError naming ``source`` and the rows when a (track_id, frame) occurs twice.
    """
    df = df.with_columns(heading_expr().alias("h"), (pl.col("track_id").rank("dense") - 1).cast(pl.Int64).alias("ai"))
    agents = df.unique(subset="ai", keep="first", maintain_order=True).sort("ai").select(
        "track_id", "agent_type", "agent_group")
    A = agents.height
    ai = df["ai"].to_numpy()
    frame = df["frame"].to_numpy()
    f0 = int(frame.min()) if len(frame) else 0
    fi = frame - f0
    F = int(fi.max()) + 1 if len(fi) else 0
    cell = fi * (A + 1) + ai
    dup = np.flatnonzero(np.bincount(cell, minlength=F * (A + 1))[cell] > 1)
    if len(dup):
        raise ValueError(f"{source}: rows {dup[:5].tolist()}: duplicate (track_id, frame)")
    xv, yv = df["x"].to_numpy(), df["y"].to_numpy()
    xyh = np.full((3, F, A + 1), np.nan)
    xyh[0, fi, ai], xyh[1, fi, ai], xyh[2, fi, ai] = xv, yv, df["h"].to_numpy()
    gcode = np.full(A + 1, -1, dtype=np.int8)
    gcode[:A] = agents["agent_group"].replace_strict({g: i for i, g in enumerate(AGENT_GROUPS)}, return_dtype=pl.Int8)
    slots, cnt = choose_slots(fi, ai, xv, yv, F, A, max_agents)
    loc = df["location"][0] if df.height else ""
    return DenseRecord(dataset, record, loc, hz, f0, xyh, agents, gcode, slots, cnt, np.maximum(cnt - max_agents, 0))


def t0_frames(n_frames: int, n_present: np.ndarray, history: int, future: int, stride: int) -> np.ndarray:
    """Frame indices (from the record's first frame) of the samples: whole window inside, someone present."""
    if n_frames < history + future:
        return np.zeros(0, dtype=np.int64)
    fr = np.arange(history - 1, n_frames - future, stride, dtype=np.int64)
    return fr[n_present[fr] > 0]


def _scatter(out: np.ndarray, s: np.ndarray, v: np.ndarray, packed: np.ndarray) -> None:
    """``out[s[n], c, t, v[n]] = packed[c, t, n]`` for out (S, C, T, V) and packed (C, T, N)."""
    S, C, T, V = out.shape
    out.reshape(S, C * T, V)[s, :, v] = packed.reshape(C * T, -1).T


def choose_slots(fi: np.ndarray, ai: np.ndarray, x: np.ndarray, y: np.ndarray, F: int, A: int,
                 max_agents: int) -> tuple[np.ndarray, np.ndarray]:
    """The slots of every frame: its agents nearest the centre of all present agents first (ties: track order).

    Args: one row per (frame ``fi``, agent ``ai``) observation with position ``x``, ``y`` (m), in
    (agent, frame) order; F frames, A agents, ``max_agents`` = V slots.
    Returns: slots (F, V) agent index per slot (A = empty), agents present per frame (F,).
    The online predictor calls it with one frame (F = 1), so its slot choice is this one.
    """
    cnt = np.bincount(fi, minlength=F)
    with np.errstate(invalid="ignore", divide="ignore"):
        cx = np.bincount(fi, weights=x, minlength=F) / cnt
        cy = np.bincount(fi, weights=y, minlength=F) / cnt
    d2 = (x - cx[fi]) ** 2 + (y - cy[fi]) ** 2
    order = np.lexsort((ai, d2, fi))
    starts = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    rank = np.arange(len(order)) - starts[fi[order]]
    keep = rank < max_agents
    slots = np.full((F, max_agents), A, dtype=np.int64)
    slots[fi[order][keep], rank[keep]] = ai[order][keep]
    return slots, cnt


def gather(d: DenseRecord, fr0: np.ndarray, history: int, future: int, target_policy: str) -> dict[str, np.ndarray]:
    """All windows of one record at once: arrays of :data:`satp.contracts.window_store.ARRAYS` for the t0 frames ``fr0``.

    The N occupied (sample, slot) pairs are gathered with one flat fancy index
    into the dense (3, F, A+1) array as (C, T, N) arrays (T = history + future;
    pairs innermost, so every numpy operation runs over long contiguous rows),
    computed on packed, and scattered into the zero-filled (S, ...) outputs.
    """
    T, S, V, A1 = history + future, len(fr0), d.slots.shape[1], d.n_agents + 1
    hp = history - 1
    ag = d.slots[fr0]  # (S, V)
    present = ag < d.n_agents
    s, v = np.nonzero(present)
    N = len(s)
    fidx = (fr0[s] - hp)[None, :] * A1 + (np.arange(T) * A1)[:, None] + ag[s, v][None, :]  # (T, N)
    flat = d.xyh.reshape(3, -1)
    xy = np.take(flat[:2], fidx, axis=1)  # (2, T, N)
    obs = ~np.isnan(xy[0])  # (T, N)
    unobs = ~obs
    with np.errstate(invalid="ignore", divide="ignore"):
        n = np.bincount(s, minlength=S)
        origin = np.stack([np.bincount(s, xy[0, hp], S), np.bincount(s, xy[1, hp], S)], axis=1) / n[:, None]
    xy -= origin[s].T[:, None, :]
    np.copyto(xy, 0.0, where=unobs[None])
    pf = np.zeros((4, history, N), np.float32)
    np.subtract(xy[:, 1:history], xy[:, :hp], out=pf[:2, 1:], casting="same_kind")
    np.copyto(pf[:2, 1:], 0.0, where=(unobs[1:history] | unobs[:hp])[None])
    pf[2] = np.take(flat[2], fidx[:history])
    np.copyto(pf[2], 0.0, where=unobs[:history])
    pf[3] = obs[:history]
    is_t = obs.all(0) if target_policy == "full" else obs[history:].any(0)
    out = {
        "features": np.zeros((S, 4, history, V), np.float32), "hist_xy": np.zeros((S, 2, history, V)),
        "fut_xy": np.zeros((S, 2, future, V)), "fut_mask": np.zeros((S, future, V), bool),
        "present": present, "target": np.zeros((S, V), bool), "origin": origin, "group": d.group[ag],
    }
    _scatter(out["features"], s, v, pf)
    _scatter(out["hist_xy"], s, v, xy[:, :history])
    _scatter(out["fut_xy"], s, v, xy[:, history:])
    out["fut_mask"][s, :, v] = obs[history:].T
    out["target"][s, v] = is_t
    return out


def _index_rows(d: DenseRecord, arrays: dict, fr0: np.ndarray, sid0: int, split: np.ndarray) -> tuple[pl.DataFrame, pl.DataFrame]:
    """Index and samples rows of one record's windows; ``split`` (S,) names each window's split."""
    s, v = np.nonzero(arrays["present"])
    a = d.slots[fr0][s, v]
    t0 = (fr0 + d.frame0) / d.hz
    split = np.asarray(split, dtype=object)
    index = d.agents[a].select(
        pl.Series("sample_id", (s + sid0).astype(np.int64)), pl.lit(d.dataset).alias("dataset"),
        pl.lit(d.record).alias("record"), pl.Series("t0", t0[s]), pl.Series("split", split[s], dtype=pl.String),
        pl.Series("slot", v.astype(np.int16)), "track_id", "agent_type", "agent_group",
        pl.Series("is_target", arrays["target"][s, v]),
    )
    samples = pl.DataFrame({
        "sample_id": np.arange(sid0, sid0 + len(fr0), dtype=np.int64), "dataset": d.dataset,
        "location": d.location, "record": d.record, "t0": t0, "split": pl.Series(split, dtype=pl.String),
        "n_agents": arrays["present"].sum(1).astype(np.int64), "n_targets": arrays["target"].sum(1).astype(np.int64),
        "n_dropped": d.n_dropped[fr0].astype(np.int64),
    })
    return index, samples


class _NpyAppender:
    """Write an .npy file of known shape by appending C-ordered chunks along axis 0."""

    def __init__(self, path: Path, dtype, shape: tuple[int, ...]):
        self.f = open(path, "wb")
        np.lib.format.write_array_header_1_0(
            self.f, {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False, "shape": shape}
        )
        self.dtype, self.shape, self.rows = np.dtype(dtype), shape, 0

    def append(self, a: np.ndarray) -> None:
        a = np.ascontiguousarray(a, dtype=self.dtype)
        if a.shape[1:] != self.shape[1:]:
            raise ValueError(f"{self.f.name}: chunk shape {a.shape} does not fit {self.shape}")
        a.tofile(self.f)
        self.rows += len(a)

    def close(self) -> None:
        self.f.close()
        if self.rows != self.shape[0]:
            raise RuntimeError(f"{self.f.name}: wrote {self.rows} rows, header says {self.shape[0]}")


def _shapes(S: int, history: int, future: int, V: int) -> dict[str, tuple[int, ...]]:
    return {
        "features": (S, len(CHANNELS), history, V), "hist_xy": (S, 2, history, V), "fut_xy": (S, 2, future, V),
        "fut_mask": (S, future, V), "present": (S, V), "target": (S, V), "origin": (S, 2), "group": (S, V),
    }


def _scan_record(path: Path) -> tuple[int, int, np.ndarray, float]:
    """(first frame, n_frames, agents per frame (F,), hz) of a record from its frame and t columns only."""
    df = pl.read_parquet(path, columns=["frame", "t"])
    fr = df["frame"].to_numpy()
    if not len(fr):
        return 0, 0, np.zeros(0, dtype=np.int64), 2.0
    f0 = int(fr.min())
    fi = fr - f0
    F = int(fi.max()) + 1
    return f0, F, np.bincount(fi, minlength=F), infer_hz(df, path)


def _count_samples(scan: tuple[int, int, np.ndarray, float], key: tuple[str, str], plan: SplitPlan,
                   history: int, future: int, stride: int) -> tuple[int, int, int, dict[str, int], int]:
    """(n_samples, n_frames, n_empty_t0, samples per split, n dropped in split gaps) of a scanned record."""
    _, F, cnt, _ = scan
    n_all = len(np.arange(history - 1, F - future, stride)) if F >= history + future else 0
    fr0 = t0_frames(F, cnt, history, future, stride)
    sp = plan.window_splits(*key, fr0, history, future)
    kept = sp[sp != ""]
    per = {s: int((kept == s).sum()) for s in SPLITS}
    return len(kept), F, n_all - len(fr0), per, len(fr0) - len(kept)


def _holding_the_data_lock(fn):
    """Run ``fn(data_dir, ...)`` holding DATA_DIR's writer lock (:func:`satp.data.lock.data_folder`; re-entrant,
    so the CLI and ``satp run``, which already hold it, do not deadlock)."""

    @functools.wraps(fn)
    def wrapper(data_dir, *args, **kwargs):
        from satp.data.lock import data_folder

        if not Path(data_dir).is_dir():
            return fn(data_dir, *args, **kwargs)  # fn names the missing folder
        with data_folder(data_dir):
            return fn(data_dir, *args, **kwargs)

    return wrapper


@_holding_the_data_lock
def build_windows(
    data_dir: str | Path,
    history: int = 6,
    future: int = 6,
    stride: int = 1,
    max_agents: int = 120,
    neighbor_radius: float = DEFAULT_NEIGHBOR_RADIUS,
    max_hop: int = 2,
    splits: SplitSpec | dict | str | Path | None = None,
    target_policy: str = "full",
    force: bool = False,
    require_splits: tuple[str, ...] | list[str] = TRAINING_SPLITS,
    backend: str = "local",
    workers: int = 1,
) -> dict[str, Any]:
    """Build ``DATA_DIR/windows/`` from ``DATA_DIR/tracks_2hz/``; return the build report.

    Args:
        data_dir: the DATA_DIR.
        history, future: frames of history (t0 included) and future (T_h, T_f).
        stride: frames between consecutive t0 of a record.
        max_agents: V, agent slots per sample.
        neighbor_radius: fixed-graph radius in metres (stored in meta.json).
        max_hop: fixed-graph hops (stored in meta.json).
        splits: a :class:`SplitSpec`, dict, TOML/JSON path or None (defaults): record-level or
            time-block splits into train / val / calib / test (:mod:`satp.data.splits`).
        target_policy: ``"full"`` or ``"t0"`` (see module docstring).
        force: rebuild even when ``windows/manifest.json`` matches.
        require_splits: splits that must get at least one sample (default train and val, which
            training needs); an empty one raises ValueError naming the fractions and records.
            ``()`` for test-only data.
        backend, workers: where the records' windows are computed (:func:`satp.parallel.map_records`;
            default ``"local"``, 1: in this process). Not part of the manifest: the output is the same.

    Skips the work (report ``skipped: true``) when the manifest (input hash of
    tracks_2hz + parameters) matches.
    """
    if target_policy not in TARGET_POLICIES:
        raise ValueError(f"target_policy must be one of {TARGET_POLICIES}, got {target_policy!r}")
    if history < 1 or future < 1 or stride < 1 or max_agents < 1:
        raise ValueError("history, future, stride and max_agents must be >= 1")
    check_backend(backend, workers)
    t_start = time.perf_counter()
    data_dir = Path(data_dir)
    out_dir = DataLayout(data_dir).windows
    files = record_files(data_dir)
    spec = SplitSpec.from_obj(splits)
    bad_req = sorted(set(require_splits) - set(SPLITS))
    if bad_req:
        raise ValueError(f"require_splits: unknown split(s) {bad_req}; expected some of {list(SPLITS)}")
    scans = [_scan_record(p) for _, _, p in files]
    hzs = sorted({sc[3] for sc in scans if sc[1]})
    if len(hzs) > 1:
        raise ValueError(f"{data_dir / 'tracks_2hz'}: records on different grid rates {hzs} Hz")
    plan = spec.plan([(d, r, sc[0], sc[1]) for (d, r, _), sc in zip(files, scans)], hzs[0] if hzs else 2.0,
                     history + future)
    assignment = plan.records
    params = {
        "history": history, "future": future, "stride": stride, "max_agents": max_agents,
        "neighbor_radius": float(neighbor_radius), "max_hop": max_hop, "target_policy": target_policy,
        "splits": spec.to_dict(), "assignment": {f"{d}/{r}": s for (d, r), s in sorted(assignment.items())},
    }
    if spec.mode == "time_block":
        params["blocks"] = plan.block_table()
        params["gap_frames"] = plan.gap
    manifest = make_manifest("windows", {"tracks_2hz": tree_hash(DataLayout(data_dir).tracks_2hz)}, params)
    if not force and manifest_matches(out_dir / "manifest.json", manifest) and (out_dir / "build_report.json").exists():
        return {**read_json(out_dir / "build_report.json"), "skipped": True}
    counts = [_count_samples(sc, (d, r), plan, history, future, stride) for (d, r, _), sc in zip(files, scans)]
    _require(spec, files, counts, assignment, require_splits)
    shapes = _shapes(sum(c[0] for c in counts), history, future, max_agents)
    with atomic_path(out_dir) as tmp:
        tmp.mkdir(parents=True)
        recs, index, samples, hz = _write_records(tmp, files, counts, shapes, plan, params, backend, workers)
        prov = {"manifest_key": manifest["key"], "inputs": manifest["inputs"], "params": params}
        write_parquet(index.to_arrow(), tmp / "index.parquet", metadata=prov)
        write_parquet(samples.to_arrow(), tmp / "samples.parquet", metadata=prov)
        report = _report(recs, samples, params, time.perf_counter() - t_start)
        write_json(tmp / "meta.json", _meta(params, hz, shapes, report))
        write_json(tmp / "build_report.json", report)
        write_json(tmp / "manifest.json", manifest)
    return {**report, "skipped": False}


def _require(spec: SplitSpec, files, counts, assignment, require_splits) -> None:
    """Refuse a build whose required splits (train, val) get no sample, naming the fractions and records."""
    per = {s: sum(c[3][s] for c in counts) for s in SPLITS}
    empty = [s for s in require_splits if per[s] == 0]
    if not empty:
        return
    datasets = sorted({d for d, _, _ in files})
    fr = {d: spec.fractions_for(d) for d in datasets}
    recs = {f"{d}/{r}": s for (d, r), s in sorted(assignment.items())}
    raise ValueError(
        f"build-windows: the {' and '.join(empty)} split{'s are' if len(empty) > 1 else ' is'} empty "
        f"(samples per split {per}); split mode {spec.mode}, fractions {fr}, test_only {list(spec.test_only)}, "
        f"records -> split {recs}. Give more records, other fractions, explicit [records], or a time-block "
        f"split (mode = \"time_block\", see satp.data.splits)")


def check_finite(d: DenseRecord, arrays: dict[str, np.ndarray], fr0: np.ndarray, history: int,
                 source: str | Path = "<table>") -> None:
    """Refuse to write non-finite window tensors: ValueError naming the record, the track and the time.

    Checks ``origin``, ``hist_xy``, ``fut_xy`` and ``features`` of one
    record's windows (``gather``'s output for the t0 frames ``fr0``); the first
    non-finite value names its track and time t (s) on the record's clock.
    """
    for k in ("origin", "hist_xy", "fut_xy", "features"):  # a non-finite origin spoils every slot: name it first
        bad = ~np.isfinite(arrays[k])
        if not bad.any():
            continue
        idx = np.argwhere(bad)[0]
        s = int(idx[0])
        if k == "origin":  # the scene mean: name the present agent with the largest coordinates at t0
            frame = int(fr0[s])
            ag = d.slots[frame][arrays["present"][s]]
            mag = np.nan_to_num(np.abs(d.xyh[:2, frame, ag]), nan=0.0, posinf=np.inf).max(0)
            agent = int(ag[np.argmax(mag)])
        else:
            t = int(idx[2])
            frame = int(fr0[s]) - (history - 1) + t if k != "fut_xy" else int(fr0[s]) + 1 + t
            agent = int(d.slots[fr0[s], idx[3]])
        x, y, h = d.xyh[:, frame, agent]
        raise ValueError(
            f"{source}: record {d.dataset}/{d.record}, track {d.agents['track_id'][agent]}, t = {(frame + d.frame0) / d.hz:g} s: "
            f"window tensor {k} would hold a non-finite value (x = {x:g}, y = {y:g}, heading = {h:g}); "
            "nothing written. Positions this large are outside the ingest's plausibility bounds (satp.data.ingest.bounds)")


def _record_windows(df: pl.DataFrame, hz: float, ds: str, rec: str, path: Path, count, sid: int, plan: SplitPlan,
                    params) -> tuple[dict[str, np.ndarray], pl.DataFrame, pl.DataFrame, dict]:
    """One record's windows: (arrays, index rows, samples rows, record report); sample ids from ``sid``."""
    H, Fu, V = params["history"], params["future"], params["max_agents"]
    n_s, _, n_empty, _, n_gap = count
    d = densify(df, ds, rec, V, hz, path)
    fr0 = t0_frames(d.n_frames, d.n_present, H, Fu, params["stride"])
    split = plan.window_splits(ds, rec, fr0, H, Fu)
    fr0, split = fr0[split != ""], split[split != ""]
    if len(fr0) != n_s:
        raise RuntimeError(f"{path}: {len(fr0)} samples, the counting pass found {n_s}")
    arrays = gather(d, fr0, H, Fu, params["target_policy"])
    check_finite(d, arrays, fr0, H, path)
    idx, smp = _index_rows(d, arrays, fr0, sid, split)
    return arrays, idx, smp, _record_report(d, fr0, arrays, plan.records[(ds, rec)], n_empty, H + Fu, split, n_gap)


def _window_task(task) -> tuple[float, pl.DataFrame, pl.DataFrame, dict]:
    """One record in a worker process: its arrays go to ``.npy`` shards in ``shard`` (the staging folder)."""
    (ds, rec, path), count, sid, plan, params, shard = task
    df = read_record(path)
    hz = infer_hz(df, path)
    arrays, idx, smp, report = _record_windows(df, hz, ds, rec, path, count, sid, plan, params)
    shard.mkdir(parents=True, exist_ok=True)
    for k in ARRAYS:
        np.save(shard / f"{k}.npy", np.ascontiguousarray(arrays[k], dtype=DTYPES[k]), allow_pickle=False)
    return hz, idx, smp, report


def _write_records(tmp: Path, files, counts, shapes, plan: SplitPlan, params, backend: str = "local",
                   workers: int = 1) -> tuple[list, pl.DataFrame, pl.DataFrame, float]:
    """Process the records in order, appending their arrays to the .npy files in ``tmp``.

    Returns (per-record reports, index, samples, hz).
    """
    recs, index_parts, sample_parts, hz_seen, sid = [], [], [], set(), 0
    writers = {k: _NpyAppender(tmp / f"{k}.npy", DTYPES[k], shapes[k]) for k in ARRAYS}
    try:
        if not is_serial(backend, workers):
            return _write_parallel(tmp, files, counts, plan, params, backend, workers, writers)
        for (ds, rec, path), count in progress(
            list(zip(files, counts)), desc="build-windows", unit="record", disable=None
        ):
            df = read_record(path)
            hz = infer_hz(df, path)
            hz_seen.add(hz)
            if len(hz_seen) > 1:
                raise ValueError(f"{path}: grid rate {hz} Hz differs from other records ({sorted(hz_seen)})")
            arrays, idx, smp, report = _record_windows(df, hz, ds, rec, path, count, sid, plan, params)
            for k in ARRAYS:
                writers[k].append(arrays[k])
            index_parts.append(idx)
            sample_parts.append(smp)
            recs.append(report)
            sid += count[0]
    finally:
        for w in writers.values():
            w.f.close()
    for w in writers.values():
        w.close()
    index = schemas.load("windows_index").conform(_concat(index_parts, _empty_index()))
    return recs, index, _concat(sample_parts, _empty_samples()), (hz_seen.pop() if hz_seen else 2.0)


def _write_parallel(tmp: Path, files, counts, plan: SplitPlan, params, backend: str, workers: int,
                    writers: dict) -> tuple[list, pl.DataFrame, pl.DataFrame, float]:
    """:func:`_write_records` with one task per record (:func:`satp.parallel.map_records`), shards in ``tmp``."""
    sids = np.concatenate([[0], np.cumsum([c[0] for c in counts], dtype=np.int64)])[:-1]
    shards = tmp / ".shards"
    tasks = [(f, c, int(s), plan, params, shards / f"{i:06d}") for i, (f, c, s) in enumerate(zip(files, counts, sids))]
    out = map_records(_window_task, tasks, backend=backend, workers=workers)
    recs, index_parts, sample_parts, hz_seen = [], [], [], set()
    for (_, _, path), task, (hz, idx, smp, report) in zip(files, tasks, out):
        hz_seen.add(hz)
        if len(hz_seen) > 1:
            raise ValueError(f"{path}: grid rate {hz} Hz differs from other records ({sorted(hz_seen)})")
        for k in ARRAYS:
            writers[k].append(np.load(task[-1] / f"{k}.npy", mmap_mode="r", allow_pickle=False))
        index_parts.append(idx)
        sample_parts.append(smp)
        recs.append(report)
    for w in writers.values():
        w.f.close()
    for w in writers.values():
        w.close()
    import shutil

    shutil.rmtree(shards, ignore_errors=True)
    index = schemas.load("windows_index").conform(_concat(index_parts, _empty_index()))
    return recs, index, _concat(sample_parts, _empty_samples()), (hz_seen.pop() if hz_seen else 2.0)


def _meta(params: dict, hz: float, shapes: dict, report: dict) -> dict[str, Any]:
    keys = ("history", "future", "stride", "max_agents", "neighbor_radius", "max_hop", "target_policy")
    return {
        **{k: params[k] for k in keys},
        "hz": hz, "step_s": 1.0 / hz, "channels": list(CHANNELS), "n_samples": report["n_samples"],
        "shapes": {k: list(v) for k, v in shapes.items()}, "dtypes": {k: np.dtype(v).name for k, v in DTYPES.items()},
        "groups": list(AGENT_GROUPS), "origin": "world metres = origin + relative position (translation only)",
        "samples_per_split": report["samples_per_split"], "assignment": params["assignment"],
        **({"blocks": params["blocks"], "gap_frames": params["gap_frames"]} if "blocks" in params else {}),
    }


def _concat(parts: list[pl.DataFrame], empty: pl.DataFrame) -> pl.DataFrame:
    return pl.concat(parts, how="vertical") if parts else empty


def _empty_index() -> pl.DataFrame:
    return pl.DataFrame(schema=schemas.load("windows_index").polars_schema())


def _empty_samples() -> pl.DataFrame:
    return pl.DataFrame(schema={
        "sample_id": pl.Int64, "dataset": pl.String, "location": pl.String, "record": pl.String, "t0": pl.Float64,
        "split": pl.String, "n_agents": pl.Int64, "n_targets": pl.Int64, "n_dropped": pl.Int64,
    })


def _record_report(d: DenseRecord, fr0, arrays, split: str, n_empty: int, window: int, sample_split: np.ndarray,
                   n_gap: int) -> dict[str, Any]:
    return {
        "dataset": d.dataset, "record": d.record, "split": split, "n_frames": d.n_frames, "n_tracks": d.n_agents,
        "n_samples": len(fr0), "samples_per_split": {s: int((sample_split == s).sum()) for s in SPLITS},
        "gap_dropped": int(n_gap), "too_short": bool(d.n_frames < window), "empty_t0": int(n_empty),
        "agents_kept": int(arrays["present"].sum()), "agents_dropped": int(d.n_dropped[fr0].sum()),
        "samples_with_dropped": int((d.n_dropped[fr0] > 0).sum()), "targets": int(arrays["target"].sum()),
    }


def _report(recs: list[dict], samples: pl.DataFrame, params: dict, seconds: float) -> dict[str, Any]:
    per_split = {s: int((samples["split"] == s).sum()) for s in SPLITS}
    return {
        "n_records": len(recs), "n_samples": samples.height, "samples_per_split": per_split,
        "records_per_split": {s: sum(r["split"] == s for r in recs) for s in (*SPLITS, "time_block")},
        "gap_dropped": sum(r["gap_dropped"] for r in recs),
        "agents_kept": sum(r["agents_kept"] for r in recs), "agents_dropped": sum(r["agents_dropped"] for r in recs),
        "samples_with_dropped": sum(r["samples_with_dropped"] for r in recs),
        "max_dropped_in_sample": int(samples["n_dropped"].max() or 0) if samples.height else 0,
        "targets": sum(r["targets"] for r in recs), "empty_t0": sum(r["empty_t0"] for r in recs),
        "records_too_short": [f"{r['dataset']}/{r['record']}" for r in recs if r["too_short"]],
        "records": recs, "params": params, "seconds": round(seconds, 3),
    }

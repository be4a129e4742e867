"""Replay a raw recording through the online predictor: per-step latency and an animation of the scene.

``replay(RUN_DIR, RAW_RECORD, out_dir=DIR)`` reads one raw SinD record folder
or one INTERACTION ``vehicle_tracks_NNN.csv`` (or ``pedestrian_tracks_NNN.csv``)
with the ingest adapters (:mod:`satp.data.ingest`, the same canonical tracks rows
``satp ingest`` writes), feeds it frame by frame at the raw rate (so the
resampling path runs) to :class:`satp.online.SelfAwarePredictor`, times every
``.step`` (``time.perf_counter``, ms) and writes

* ``DIR/latency.parquet``: one row (method, variant, device, threads, frames, agents_mean
  (agents per raw frame), p50_ms, p95_ms, p99_ms, max_ms over every step); the file's
  metadata holds the same statistics over the steps that predicted (``predicting``);
* ``DIR/replay.html``: the animation (:mod:`satp.online.animate`);
* ``DIR/predictions.parquet``: every reported agent and step (:meth:`StepResult.to_polars`).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import polars as pl
import torch

from satp.commit import Commit
from satp.console import progress
from satp.io import write_parquet

LATENCY_COLUMNS = ("method", "variant", "device", "threads", "frames", "agents_mean", "p50_ms", "p95_ms", "p99_ms",
                   "max_ms")


def read_raw_record(path: str | Path) -> tuple[str, str, pl.DataFrame]:
    """(dataset, record, canonical tracks rows sorted by t, track_id) of one raw record.

    ``path``: a SinD record folder (holding ``Veh_smoothed_tracks.csv`` / ``Ped_smoothed_tracks.csv``)
    or an INTERACTION ``vehicle_tracks_NNN.csv`` / ``pedestrian_tracks_NNN.csv`` file (both of NNN are read).
    """
    from satp.data.ingest import InteractionAdapter, SindAdapter
    from satp.data.ingest.report import FileReport

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such raw record (a SinD record folder or an INTERACTION tracks CSV)")
    if path.is_file():
        adapter, root = InteractionAdapter(), path.parent
        num = path.stem.rsplit("_", 1)[-1]
        pick = lambda recs: [r for r in recs if r.record.endswith(f"_{num}")]  # noqa: E731
    else:
        adapter, root = SindAdapter(), path
        pick = lambda recs: [r for r in recs if r.record == path.name] or recs  # noqa: E731
    recs = pick(adapter.discover(root))
    if len(recs) != 1:
        names = ", ".join(r.record for r in recs[:5])
        raise ValueError(f"{path}: {len(recs)} records found ({names}); give one record folder or tracks CSV")
    rec = recs[0]
    parts = []
    for f in rec.files:
        if not f.kind.endswith("tracks"):
            continue
        rep = FileReport(adapter.dataset, rec.record, f.kind, str(f.path))
        parts += [df for table, df in adapter.read(rec, f, rep) if table == "tracks"]
    if not parts:
        raise ValueError(f"{path}: record {rec.record} has no track files")
    df = pl.concat(parts).sort(["t", "track_id"])
    if df.height == 0:
        raise ValueError(f"{path}: record {rec.record} has no track rows")
    return adapter.dataset, rec.record, df


def raw_frames(tracks: pl.DataFrame) -> list[pl.DataFrame]:
    """The rows of each raw time t (one frame each), in time order."""
    return tracks.sort(["t", "track_id"]).partition_by("t", maintain_order=True)


def _stats(ms: np.ndarray) -> dict[str, float]:
    if not len(ms):
        return {"p50_ms": float("nan"), "p95_ms": float("nan"), "p99_ms": float("nan"), "max_ms": float("nan")}
    p50, p95, p99 = np.percentile(ms, [50, 95, 99])
    return {"p50_ms": float(p50), "p95_ms": float(p95), "p99_ms": float(p99), "max_ms": float(ms.max())}


def replay(run_dir: str | Path, raw_record: str | Path, method: str = "sa", variant: str | None = None,
           out_dir: str | Path | None = None, device: str = "cpu", threads: int = 2, alpha: float = 0.1,
           max_frames: int | None = None, animate: bool = True, mondrian: bool = False) -> dict:
    """Stream ``raw_record`` through RUN_DIR's method; returns {latency (1-row frame), predicting (stats), paths}.

    ``out_dir`` default: ``RUN_DIR/../replay/<record>``; ``threads``: torch intra-op threads;
    ``max_frames``: stop after that many raw frames; ``mondrian``: per-agent-group conformal radii.
    """
    from satp.online import SelfAwarePredictor

    dataset, record, tracks = read_raw_record(raw_record)
    old = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    try:
        p = SelfAwarePredictor.from_run(run_dir, method=method, variant=variant, device=device, dataset=dataset,
                                        alpha=alpha, mondrian=mondrian)
        frames = raw_frames(tracks)[:max_frames]
        if not frames:
            raise ValueError(f"{raw_record}: no frames")
        ms, n_in, results = np.zeros(len(frames)), np.zeros(len(frames)), []
        for i, fr in enumerate(progress(frames, desc=f"replay {record}", unit="frame")):
            t0 = time.perf_counter()
            r = p.step(fr)
            ms[i] = (time.perf_counter() - t0) * 1e3
            n_in[i] = fr.height
            if r.n:
                results.append(r)
    finally:
        torch.set_num_threads(old)
    pred_steps = _predicting_mask(frames, results)
    dev = str(p.device) if p.device is not None else device
    row = {"method": p.method.method, "variant": p.method.variant, "device": dev, "threads": int(threads),
           "frames": len(frames), "agents_mean": float(n_in.mean()), **_stats(ms)}
    latency = pl.DataFrame([row]).select(LATENCY_COLUMNS)
    predicting = {"frames": int(pred_steps.sum()), "agents_mean": float(np.mean([r.n for r in results])) if results
                  else 0.0, **_stats(ms[pred_steps])}
    out = Path(out_dir) if out_dir is not None else Path(run_dir).parent / "replay" / record
    out.mkdir(parents=True, exist_ok=True)
    meta = {"dataset": dataset, "record": record, "raw_record": str(raw_record), "predicting_steps": predicting,
            "calibrated": p.calibration is not None, "alpha": alpha, "mondrian": mondrian, "torch": torch.__version__}
    paths = {"latency": out / "latency.parquet"}
    with Commit(out, "replay", hint="satp replay ... --out {folder}") as c:  # every file of the replay at one point
        write_parquet(latency.to_arrow(), c.path("latency.parquet"), metadata=meta)
        if results:
            paths["predictions"] = out / "predictions.parquet"
            table = pl.concat([r.to_polars() for r in results], how="vertical_relaxed")
            write_parquet(table.to_arrow(), c.path("predictions.parquet"), metadata=meta)
        else:
            c.remove("predictions.parquet")  # an older replay's, of frames this one did not predict
        if animate:
            from satp.online.animate import write_animation

            write_animation(c.path("replay.html"), tracks, results, p.hz,
                            title=f"{dataset}/{record}: {p.method.method} {p.method.variant}")
            paths["html"] = out / "replay.html"
        c.commit()
    return {"latency": latency, "predicting": predicting, "paths": {k: str(v) for k, v in paths.items()},
            "results": results, "dataset": dataset, "record": record}


def _predicting_mask(frames: list[pl.DataFrame], results: list) -> np.ndarray:
    """(frames,) bool: the step of that frame reported agents."""
    t = np.array([fr["t"][0] for fr in frames])
    hit = np.isin(t, np.array([r.t for r in results]))
    return hit

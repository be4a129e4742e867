"""Parameters and time per frame of every method in a run (Table I, last two columns; issues 5 and 19).

A *frame* is one test sample with all its present agents, as a batch of one:
the timed region covers moving the (CPU) inputs to the device, building the fixed
graph, the predictor's trajectories for every present agent and the method's
diagnostics (the runners of :mod:`satp.stages.baselines`; ``sa`` = predictor +
self-awareness module).

Two paths (column ``path``): ``plan``, the predictor and every SA variant through
the frozen predictor's inference plan (:mod:`satp.models.fast`; the online API's
path, the same function to float rounding), and ``eager``, every method's eager
modules. Table I reports the plan for the predictor and ``sa``; the eager rows
stay in the table for the like-for-like comparison with the baselines, which
have no plan (MC dropout samples its decoders, MU decodes per maneuver), and
each row's ratio is to the predictor on the same path. Frames are gathered
from the memory-mapped windows before timing. All methods and paths run
round-robin on the same frame before the next frame, so background load on a
shared CPU affects them alike. After ``warmup`` frames, ``frames`` frames
(test samples, cycled when there are fewer) are timed with
``time.perf_counter`` (CUDA: ``torch.cuda.synchronize`` before the clock
stops); median and 90th percentile in ms are reported. CPU runs use
``torch.set_num_threads(threads)``.

Output: ``RUN_DIR/efficiency.parquet`` (schema ``efficiency``) and a printed
table of ratios to the predictor alone on the same device and path.
"""

from __future__ import annotations

import platform
import time
from pathlib import Path
from typing import Callable

import numpy as np
import polars as pl
import torch

from satp.contracts.layout import RunLayout
from satp.contracts.methods import SA_DEFAULT
from satp.contracts import schemas
from satp.console import progress, say
from satp.stages.baselines import available_methods, load_runner
from satp.io import git_commit, write_parquet
from satp.contracts.paths import run_data_dir
from satp.engine.batches import data_hash, gather_batch, windows_path
from satp.contracts.window_store import WindowStore
from satp.device import resolve
from satp.eval.efficiency import format_ratios
from satp.engine.runners import predict_with_sa
from satp.models.base import GripAdapter, PredictorOutput
from satp.models.sa import SAModule, step_estimates

PAPER_SA_VARIANT = SA_DEFAULT


def _devices(device: str) -> list[torch.device]:
    if device == "auto":
        return [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"--device {device}: CUDA is not available on this machine")
    return [dev]


def _label(method: str, sa_variant: str = PAPER_SA_VARIANT) -> str:
    """'sa:<sa_variant>' -> 'sa' (exactly the named variant; never another one), else kept."""
    return "sa" if method == f"sa:{sa_variant}" else method


def _methods(run_dir: Path, methods: list[str] | None, sa_variant: str) -> list[str]:
    """The methods to time: ``methods`` (``sa`` = ``sa:<sa_variant>``) or all trained ones; every one must be there."""
    have = available_methods(run_dir)
    if methods is None:
        sas = [m for m in have if m.startswith("sa:")]
        if sas and f"sa:{sa_variant}" not in sas:
            raise ValueError(f"{run_dir}: SA variant sa:{sa_variant} is not trained (no "
                             f"{run_dir / 'sa' / sa_variant / 'best.pt'}; trained: {', '.join(sas)}); train it or "
                             "name the variants to time")
        return have
    names = [f"sa:{sa_variant}" if m == "sa" else m for m in methods]
    missing = [m for m in names if m not in have]
    if missing:
        raise ValueError(f"{run_dir}: not trained: {', '.join(missing)} (trained: {', '.join(have) or 'nothing'})")
    return names


def _frames(store: WindowStore, n: int) -> np.ndarray:
    ids = store.sample_ids("test")
    if len(ids) == 0:
        raise ValueError(f"{store.path / 'samples.parquet'}: no test samples to time")
    return np.resize(np.sort(ids), n)


def _time_device(runners: dict, batches: list[dict], dev: torch.device, warmup: int) -> dict:
    """Round-robin timing: per frame, every runner once. Returns {key: (frames,) ms}, runners' keys."""
    times = {m: [] for m in runners}
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda *_: None)
    for i, batch in enumerate(progress(batches, desc=f"bench {dev.type}", leave=False)):
        for m, r in runners.items():
            sync()
            t0 = time.perf_counter()
            r.fn(batch, "present")
            sync()
            if i >= warmup:
                times[m].append((time.perf_counter() - t0) * 1e3)
    return {m: np.asarray(v) for m, v in times.items()}


def bench_inference(run_dir: str | Path, frames: int = 200, threads: int = 2, device: str = "auto",
                    warmup: int = 20, methods: list[str] | None = None, quiet: bool = False,
                    sa_variant: str = PAPER_SA_VARIANT) -> pl.DataFrame:
    """Time every method present in RUN_DIR (or ``methods``); write RUN_DIR/efficiency.parquet.

    Args:
        frames: timed frames per method and device (>= 1; the paper-style figure uses >= 200).
        threads: torch intra-op threads for the CPU runs.
        device: auto (CPU, plus CUDA when present), cpu or cuda.
        warmup: untimed frames first.
        methods: the methods to time (``sa`` = ``sa:<sa_variant>``); default: every trained one. A named
            method or variant that is not trained raises ValueError (no other one is timed in its place).
        sa_variant: the SA variant labelled ``sa`` (the paper's by default); when the run has SA variants
            but not this one, the default method list raises ValueError naming it.

    Returns: the efficiency table (method, path, params, ms_per_frame, ms_p90, device, threads,
    agents_per_frame): one row per method and path (``plan`` for the predictor and SA variants where
    the predictor has an inference plan, ``eager`` for every method).
    """
    run_dir = Path(run_dir)
    store = WindowStore(windows_path(run_data_dir(run_dir)))
    names = _methods(run_dir, methods, sa_variant)
    if "predictor" not in names:
        raise FileNotFoundError(f"{run_dir / 'predictor' / 'best.pt'}: the predictor is needed as the reference")
    ids = _frames(store, frames + warmup)
    cpu_batches = [gather_batch(store, ids[i:i + 1]) for i in range(len(ids))]
    agents = float(np.mean([int(b["present"].sum()) for b in cpu_batches[warmup:]]))
    old_threads = torch.get_num_threads()
    rows = []
    try:
        torch.set_num_threads(threads)
        for dev in _devices(device):
            runners = {(m, "eager"): load_runner(run_dir, m, str(dev), plan=False) for m in names}
            for m in names:
                if m == "predictor" or m.startswith("sa:"):
                    r = load_runner(run_dir, m, str(dev), plan=True)
                    if r.path == "plan":
                        runners[(m, "plan")] = r
            times = _time_device(runners, cpu_batches, dev, warmup)
            dname = "cpu" if dev.type == "cpu" else f"cuda:{torch.cuda.get_device_name(dev)}"
            for (m, path), t in times.items():
                rows.append({"method": _label(m, sa_variant), "path": path, "params": runners[(m, path)].params,
                             "ms_per_frame": float(np.median(t)), "ms_p90": float(np.percentile(t, 90)),
                             "device": dname, "threads": threads, "agents_per_frame": agents})
    finally:
        torch.set_num_threads(old_threads)
    sch = schemas.load("efficiency")
    df = sch.conform(pl.DataFrame(rows))
    sch.validate(df, source=str(RunLayout(run_dir).efficiency))
    meta = {"frames": frames, "warmup": warmup, "threads": threads, "frame_sample_ids": ids[warmup:].tolist(),
            "data_hash": data_hash(store.path), "git_commit": git_commit(), "torch": torch.__version__,
            "machine": platform.processor() or platform.machine()}
    write_parquet(df.to_arrow(), RunLayout(run_dir).efficiency, metadata=meta)
    if not quiet:
        say(format_ratios(df))
    return df


def sa_frame_fn(predictor_model, predictor_meta: dict | None, sa_module: SAModule,
                device: str | torch.device = "auto") -> Callable[[dict], tuple]:
    """callable(batch) -> (PredictorOutput of the present agents, est (N, T_f) m): predictor + SA per frame.

    Eval mode, no grad, CUDA-synchronised, for the inference benchmark. ``predictor_meta`` is unused.
    """
    dev = resolve(device) if isinstance(device, str) else device
    predictor_model = predictor_model.to(dev).eval()
    sa_module = sa_module.to(dev).eval()
    label = sa_module.cfg.label

    def frame(batch: dict):
        with torch.no_grad():
            out, raw = predict_with_sa(predictor_model, sa_module, batch, "present")
            est = step_estimates(raw, label)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        return out, est

    return frame


def predictor_frame_fn(model: GripAdapter, meta: dict | None = None, device: str | torch.device = "auto",
                       all_slots: bool = False) -> Callable[[dict], PredictorOutput]:
    """A callable(batch_of_one) -> PredictorOutput that predicts every present agent of a frame.

    Eval mode, no grad; ``all_slots=True`` decodes all V slots (GRIP++'s way) for comparison.
    ``meta`` is accepted for symmetry with :func:`load_predictor` and unused.
    """
    dev = resolve(device) if isinstance(device, str) else device
    model = model.to(dev).eval()

    def frame(batch: dict) -> PredictorOutput:
        with torch.no_grad():
            out = model.predict(batch, "present", all_slots=all_slots)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        return out

    return frame

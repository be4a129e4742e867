"""Benchmark (not a test): per-frame latency of online ``SelfAwarePredictor.step`` vs the eager batch path.

On a trained run (the smoke or demo run), streams one raw record frame by
frame through ``.step`` (predictor + SA by default) and, right after every
step that predicted, times the eager path of :mod:`satp.eval.bench` (the
method's runner, ``runner.fn(batch, "present")``, batch of one) on the same
window, round-robin so that background load hits both alike. Also times the
model call alone on the online batch. Checks that the online trajectories and
estimates equal the eager runner's for the reported agents (to 1e-5).
``torch.set_num_threads(--threads)``; CPU. Prints p50 / p95 / p99 / max (ms),
the ratios online / eager and the load average (other processes on a 2-core
machine inflate multi-thread timings badly), and the model call's arithmetic floor: its matmul and
convolution FLOPs (``FlopCounterMode``) over this CPU's measured float32 GEMM rate.

Then, for the predictor + SA module alone (eager against the frozen
inference plan of :mod:`satp.models.fast`, round-robin): one frame with every
one of the V = 120 slots occupied (the paper's V; a test window of the run
with its empty slots filled by copies of its agents, shifted), and the offline
throughput in frames (windows) per second over the run's test windows in
batches of 64 (the cache stage's path) and one by one.

Usage: python benchmarks/bench_online.py --run OUT/run --record OUT/raw/sind/Synthetic/syn_4 [--threads 2]
       [--method sa] [--variant concat-lstm-distance] [--frames N]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch


def _stats(ms) -> str:
    ms = np.asarray(ms)
    if not len(ms):
        return "n=0"
    p50, p95, p99 = np.percentile(ms, [50, 95, 99])
    return f"n={len(ms):4d}  p50 {p50:7.2f}  p95 {p95:7.2f}  p99 {p99:7.2f}  max {ms.max():7.2f} ms"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, type=Path, help="RUN_DIR (or a pipeline --out)")
    ap.add_argument("--record", required=True, type=Path, help="raw SinD record folder or INTERACTION tracks CSV")
    ap.add_argument("--method", default="sa")
    ap.add_argument("--variant", default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=None, help="raw frames to stream (default: the whole record)")
    ap.add_argument("--warmup", type=int, default=30, help="untimed raw frames first")
    a = ap.parse_args()

    from satp.online import SelfAwarePredictor
    from satp.stages.baselines import baseline, load_runner
    from satp.online.replay import raw_frames, read_raw_record

    torch.set_num_threads(a.threads)
    run = a.run / "run" if (a.run / "run").is_dir() and not (a.run / "run.json").exists() else a.run
    ds, record, tracks = read_raw_record(a.record)
    p = SelfAwarePredictor.from_run(run, method=a.method, variant=a.variant, device="cpu", dataset=ds)
    name = f"sa:{p.method.variant}" if p.method.method == "sa" else (
        "predictor" if p.method.method == "predictor" else baseline(p.method.method).name)
    eager = load_runner(run, name, "cpu", plan=False)
    frames = raw_frames(tracks)[: a.frames]
    load0 = os.getloadavg()
    t_all, t_pred, t_eager, t_model, n_agents, maxdiff = [], [], [], [], [], 0.0
    for i, fr in enumerate(frames):
        t0 = time.perf_counter()
        r = p.step(fr)
        dt = (time.perf_counter() - t0) * 1e3
        if i < a.warmup:
            continue
        t_all.append(dt)
        if not r.n:
            continue
        t_pred.append(dt)
        n_agents.append(r.n)
        b = p.last_batch
        t0 = time.perf_counter()
        out = eager.fn(b, "present")
        t_eager.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        p.method.fn(b)
        t_model.append((time.perf_counter() - t0) * 1e3)
        # equality with the eager runner on the reported agents (present slots include them)
        idx = out["idx"].numpy()
        rows = np.searchsorted(idx, r.slot)
        pw = r.position[:, None, :] + out["pred_rel"].double().numpy()[rows]
        maxdiff = max(maxdiff, float(np.abs(pw - r.pred).max()))
        if r.est is not None and "est" in out and p.method.method == "sa":
            e = out["est"].double().numpy()[rows]
            e = e[..., 0] if e.ndim == 3 else e
            maxdiff = max(maxdiff, float(np.abs(e - r.est).max()))
    load1 = os.getloadavg()
    print(f"{ds}/{record}: {len(frames)} raw frames ({a.warmup} warm-up), {p.method.method} {p.method.variant}, "
          f"cpu, {a.threads} threads, torch {torch.__version__}; V = {p.V} slots, "
          f"{np.mean(n_agents) if n_agents else 0:.1f} agents reported per predicting step")
    print(f"load average before {load0[0]:.2f}, after {load1[0]:.2f} (cores: {os.cpu_count()})")
    print(f"online .step, every raw frame   {_stats(t_all)}")
    print(f"online .step, predicting frames {_stats(t_pred)}")
    print(f"eager runner (satp.eval.bench)  {_stats(t_eager)}")
    print(f"model call alone (online batch) {_stats(t_model)}")
    if t_pred and t_eager:
        r50 = np.median(t_pred) / np.median(t_eager)
        r99 = np.percentile(t_pred, 99) / np.percentile(t_eager, 99)
        print(f"ratio online/eager (predicting frames): p50 {r50:.2f}x, p99 {r99:.2f}x")
        ok = np.median(t_pred) <= 3.0 and np.percentile(t_pred, 99) <= 5.0
        print(f"target p50 <= 3 ms and p99 <= 5 ms per predicting frame: {'met' if ok else 'NOT met'}")
    # the plan is a reordering of the eager sums (tests/models/test_fast.py); the batch pipeline runs it too
    print(f"max |online - eager| over trajectories and estimates: {maxdiff:.2e} m (float rounding of the eager "
          "path; online = the batch pipeline's tables to 1e-5 m: tests/online/test_equality.py)")
    if t_model:
        _arithmetic(p, np.median(t_model), a.threads)
    if p.method.method == "sa":
        _model_only(run, p.method.variant)


def _arithmetic(p, model_ms: float, threads: int) -> None:
    """The model call's arithmetic against this CPU's float32 GEMM rate: the floor a faster path cannot pass.

    FLOPs of the last online batch by ``torch.utils.flop_counter.FlopCounterMode`` (matmuls and
    convolutions only; elementwise work is not counted, so the floor is an underestimate), and the
    GEMM rate of one 1024 x 1024 x 1024 float32 product on ``threads`` threads (MKL), the best case;
    the model's small products (22 x 60 x 180 per GRU step) run below it.
    """
    from torch.utils.flop_counter import FlopCounterMode

    fc = FlopCounterMode(display=False)
    with fc, torch.inference_mode():
        p.method.fn(p.last_batch)
    flops = fc.get_total_flops()
    x, y = torch.randn(1024, 1024), torch.randn(1024, 1024)
    for _ in range(3):
        x @ y
    t0, reps = time.perf_counter(), 20
    for _ in range(reps):
        x @ y
    peak = 2 * 1024 ** 3 * reps / (time.perf_counter() - t0)
    print(f"arithmetic of the last predicting frame ({int(p.last_batch['present'].sum())} agents, V = {p.V}): "
          f"{flops / 1e6:.0f} MFLOP in matmuls and convolutions; float32 GEMM peak here ({threads} threads, "
          f"1024^3): {peak / 1e9:.1f} GFLOP/s, so >= {flops / peak * 1e3:.2f} ms at peak; the model call "
          f"(p50 {model_ms:.2f} ms) runs at {flops / model_ms / 1e6:.1f} GFLOP/s")


def _full_frame(batch: dict) -> dict:
    """A copy of one window with all V slots occupied: empty slots take present agents' histories, shifted 3 m."""
    import torch

    b = {k: v.clone() if torch.is_tensor(v) else v for k, v in batch.items()}
    pres = b["present"][0].nonzero().squeeze(1)
    V = b["present"].shape[1]
    src = pres[torch.arange(V) % len(pres)]
    shift = torch.arange(V, dtype=torch.float64) // len(pres) * 3.0
    for k in ("features", "hist_xy", "fut_xy", "fut_mask", "group"):
        b[k] = b[k][..., src]
    b["hist_xy"] = b["hist_xy"] + shift  # broadcast over the last (slot) axis: every copy moved 3 m in x and y
    for k in ("present", "target"):
        b[k] = torch.ones_like(b[k])
    return b


def _model_only(run: Path, variant: str) -> None:
    import torch

    from satp.contracts.paths import run_data_dir
    from satp.contracts.window_store import WindowStore
    from satp.engine.batches import gather_batch, split_ids, windows_path
    from satp.engine.frozen import load_predictor, load_sa
    from satp.engine.runners import inference_plan, predict_with_sa

    adapter, _ = load_predictor(run, "cpu")
    module = load_sa(run, variant, "cpu")
    plan = inference_plan(adapter, module)
    store = WindowStore(windows_path(run_data_dir(run)))
    ids = split_ids(store, "test")
    full = _full_frame(gather_batch(store, ids[:1]))
    n = int(full["present"].sum())

    def timed(batch, pl, reps):
        ms = []
        with torch.inference_mode():
            for _ in range(reps):
                t0 = time.perf_counter()
                predict_with_sa(adapter, module, batch, "present", pl)
                ms.append((time.perf_counter() - t0) * 1e3)
        return ms

    t = {"eager": [], "plan": []}
    for _ in range(20):
        timed(full, None, 1), timed(full, plan, 1)  # warm-up
    for _ in range(100):
        t["eager"] += timed(full, None, 1)
        t["plan"] += timed(full, plan, 1)
    print(f"predictor + SA, one frame of {n} agents (V = {full['present'].shape[1]} slots all occupied):")
    for k, v in t.items():
        print(f"  {k:5s} {_stats(v)}")
    print(f"  ratio eager/plan p50 {np.median(t['eager']) / np.median(t['plan']):.2f}x")
    batches = [gather_batch(store, ids[s:s + 64]) for s in range(0, len(ids), 64)]
    ones = [gather_batch(store, ids[s:s + 1]) for s in range(min(len(ids), 200))]
    for name, bs, pl in (("batches of 64, eager", batches, None), ("batches of 64, plan", batches, plan),
                         ("one by one, eager", ones, None), ("one by one, plan", ones, plan)):
        timed(bs[0], pl, 2)
        t0 = time.perf_counter()
        for b in bs:
            timed(b, pl, 1)
        wall = time.perf_counter() - t0
        frames = sum(int(b["present"].shape[0]) for b in bs)
        print(f"offline throughput, {name}: {frames / wall:8.1f} frames/s ({frames} test windows)")


if __name__ == "__main__":
    main()

"""Benchmark the GRIP++-style predictor: training throughput and per-frame inference latency.

Compares, in the same run, our training step (the first graph convolution
aggregates before it convolves; the GRU decoders run over the target slots
only) with GRIP++'s computation of the same function (convolution before
aggregation in every block, the decoders over all V = 120 slots) and with
all-slots decoding alone, and prints ratios. Frame latency: packed against
all-slots decoding.

Data: tests/_dummies.make_windows with 48 slots (12..48 agents per sample),
zero-padded to V = 120 slots, so a sample looks like a SinD frame with a
realistic number of agents in GRIP++'s 120-slot tensor.

Usage: .venv/bin/python benchmarks/bench_predictor.py [--threads 2] [--steps 6] [--repeats 3] [--runs 200] [--device cpu]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from satp.device import resolve  # noqa: E402
from satp.models.grip import ConvTemporalGraphical, GripConfig, count_parameters  # noqa: E402
from satp.eval.bench import predictor_frame_fn
from satp.engine.frozen import build_adapter
from satp.engine.batches import gather_batch, masked_errors
from satp.contracts.window_store import WindowStore, write_windows  # noqa: E402
from tests._dummies import make_windows  # noqa: E402

GRIPPP_TRAIN_SPS = 47.0  # GRIP++'s own code on this CPU (issue 6), samples/s, 2 threads
GRIPPP_FRAME_MS = 12.8  # GRIP++'s own code on this CPU (issue 6), median ms per 120-slot frame


def padded_windows(out: Path, n: int, v_small: int = 48, V: int = 120, seed: int = 0) -> Path:
    """make_windows with v_small slots, zero-padded to V slots."""
    small = make_windows(out / "small", n_samples=n, V=v_small, seed=seed)
    st = WindowStore(small)
    arrays = {}
    for k in ("features", "hist_xy", "fut_xy", "fut_mask", "present", "target", "group"):
        a = np.asarray(st.array(k))
        pad = [(0, 0)] * (a.ndim - 1) + [(0, V - v_small)]
        arrays[k] = np.pad(a, pad, constant_values=-1 if k == "group" else 0)
    arrays["origin"] = np.asarray(st.array("origin"))
    meta = dict(st.meta, max_agents=V)
    return write_windows(out / "windows", arrays, st.index, st.samples, meta)


def train_throughput(adapter, store, ids, batch_size, steps, all_slots, grip_order=False) -> float:
    """Training samples/s; ``grip_order``: every graph convolution in GRIP++'s order (conv, then aggregate)."""
    own = ConvTemporalGraphical.forward
    if grip_order:
        ConvTemporalGraphical.forward = ConvTemporalGraphical.conv_first
    try:
        return _train_throughput(adapter, store, ids, batch_size, steps, all_slots)
    finally:
        ConvTemporalGraphical.forward = own


def _train_throughput(adapter, store, ids, batch_size, steps, all_slots) -> float:
    """Each step gathers its batch from ``store`` inside the clock (as GRIP++'s own loop loads its batches, and as
    :func:`satp.engine.training.fit` does), so that a ratio against ``fit`` compares like with like."""
    adapter.train()
    opt = torch.optim.Adam(adapter.parameters(), lr=1e-3)
    batches = [ids[i * batch_size:(i + 1) * batch_size] for i in range(steps + 2)]

    def step(b_ids):
        b = gather_batch(store, b_ids)
        opt.zero_grad(set_to_none=True)
        step_loss(adapter, b, all_slots).backward()
        opt.step()

    for b in batches[:2]:  # warm-up
        step(b)
    sync(adapter)
    t0 = time.perf_counter()
    for b in batches[2:]:
        step(b)
    sync(adapter)
    return steps * batch_size / (time.perf_counter() - t0)


def step_loss(adapter, b: dict, all_slots: bool) -> torch.Tensor:
    """The benchmark's training loss of batch ``b``: mean distance (m) over the target agents' valid steps."""
    out = adapter.predict(b, "target", all_slots=all_slots)
    err, mask = masked_errors(out, b)
    m = mask.float()
    return (err * m).sum() / m.sum().clamp(min=1)


def sync(adapter) -> None:
    if adapter.device.type == "cuda":
        torch.cuda.synchronize()


def frame_latency(frame, batch, runs: int, warmup: int = 20) -> list[float]:
    for _ in range(warmup):
        frame(batch)
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        frame(batch)
        ts.append((time.perf_counter() - t0) * 1e3)
    return ts


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--agents", type=int, default=40)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    dev = resolve(args.device)
    with tempfile.TemporaryDirectory() as tmp:
        n = args.batch_size * (args.steps + 2)
        store = WindowStore(padded_windows(Path(tmp), n))
        ids = np.arange(n)
        present = np.asarray(store.array("present"))
        target = np.asarray(store.array("target"))
        adapter = build_adapter(GripConfig(), 15.0, 2).to(dev)
        print(f"device={dev} threads={args.threads} params={count_parameters(adapter.model)} V=120 "
              f"agents/sample={present.sum(1).mean():.1f} targets/sample={target.sum(1).mean():.1f} "
              f"loadavg(1 min)={os.getloadavg()[0]:.1f}")
        modes = {"ours": (False, False), "all-slots": (True, False), "grip++": (True, True)}
        runs = {k: [] for k in modes}
        for _ in range(args.repeats):  # interleaved, so that a busy machine slows every mode alike
            for k, (all_slots, order) in modes.items():
                runs[k].append(train_throughput(adapter, store, ids, args.batch_size, args.steps, all_slots, order))
        sps = {k: statistics.median(v) for k, v in runs.items()}
        print(f"train  samples/s (median of {args.repeats})  ours={sps['ours']:.1f}  "
              f"all-slots decoding={sps['all-slots']:.1f}  GRIP++'s computation={sps['grip++']:.1f}  "
              f"ratio={sps['ours'] / sps['grip++']:.2f}x  (GRIP++'s own code, measured in issue 6 on another "
              f"machine: {GRIPPP_TRAIN_SPS} samples/s)")
        s = int(np.argmin(np.abs(present.sum(1) - args.agents)))
        batch = gather_batch(store, np.array([s]))
        n_ag = int(present[s].sum())
        adapter.eval()
        lat = {}
        for k in ("packed", "all"):
            ts = frame_latency(predictor_frame_fn(adapter, None, dev, all_slots=(k == "all")), batch, args.runs)
            lat[k] = (statistics.median(ts), float(np.percentile(ts, 90)))
        print(f"frame  ms (median / p90 over {args.runs}, batch of one, {n_ag} agents in 120 slots)  "
              f"packed={lat['packed'][0]:.2f}/{lat['packed'][1]:.2f}  all-slots={lat['all'][0]:.2f}/{lat['all'][1]:.2f}  "
              f"speed-up={lat['all'][0] / lat['packed'][0]:.2f}x  (GRIP++ code reference {GRIPPP_FRAME_MS} ms: "
              f"{GRIPPP_FRAME_MS / lat['packed'][0]:.2f}x)")


if __name__ == "__main__":
    main()

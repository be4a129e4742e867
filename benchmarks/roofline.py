"""Benchmark (not a test): online predictor + SA per frame against this machine's own arithmetic limit.

One run measures, interleaved (``--repeats`` rounds; medians):

- the FLOPs of one predicting frame's model call (``torch.utils.flop_counter.FlopCounterMode``:
  matmuls and convolutions; elementwise work is not counted), in total and per piece;
- the sustained float32 GEMM rate of this CPU at ``--threads`` threads: one 1024^3 product
  (``gemm_gflops``, the best case) and the model's own products replayed in isolation with
  random operands of the same shapes (``gemm_gflops_model``: what these small shapes allow);
- the per-frame latency of ``SelfAwarePredictor.step`` (predictor + SA, batch of one, CPU),
  p50 / p99 over the frames that predict, and each piece of the model call on the same
  window: graph input (fixed graph + model input), graph blocks, the stacked decoders (three
  predictor Seq2Seq + the SA module's), SA estimator; ``online`` = the step minus the model
  call (``as_frame``, ``push``, ``window``, the batch, world coordinates, calibration).

Headline: ``p50_ratio`` = p50 / floor, floor = FLOPs / ``gemm_gflops`` (a path that does the
same arithmetic cannot beat it); the same ratio per piece. ``--train`` adds ``train_ratio``:
satp's predictor training loop (:func:`satp.engine.training.fit`, one epoch, the data path
and loss of :func:`satp.stages.predictor.train_predictor`) in samples/s over GRIP++'s
computation (``benchmarks/bench_predictor.py``: every graph convolution in GRIP++'s order,
the decoders over all 120 slots, each batch gathered inside the clock as fit does) on the same data,
interleaved; and ``train_flop_ratio``: GRIP++'s FLOPs of one training step (forward + backward) over
satp's (the work satp skips; at equal arithmetic rates ``train_ratio`` would be this); and
``train_ratio_encoder_bound``: satp's graph encoder alone (forward + backward, interleaved with the
rest) in samples/s over GRIP++'s: the ratio satp's loop would reach if all but the encoder were free.

The frame: ``--agents`` (default 17) agents streamed at 10 Hz onto the 2 Hz grid (T_h = T_f = 6,
V = 120 slots, radius 20 m): pedestrians at 1-1.8 m/s and cars at 3-10 m/s, slowly turning, in
a 60 m square, every agent in every frame. The model, unless ``--run`` names a trained run
(its predictor and SA ``--variant``), is a fixed random GRIP++ predictor (seed 0) and SA module
(the paper's concat-lstm-distance) brought to a trained model's scales: BatchNorm running
statistics and the SA normalisation fitted on this stream's own windows (so every layer sees
unit-scale inputs, as after training). The arithmetic does not depend on the weights' values.

Usage: python benchmarks/roofline.py [--threads 2] [--agents 17] [--seconds 60] [--repeats 3] [--json] [--train]
       [--run RUN_DIR [--variant V]] [--tiny]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode, flop_registry

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

META = {"hz": 2.0, "history": 6, "future": 6, "max_agents": 120, "neighbor_radius": 20.0, "max_hop": 2}
PIECES = ("graph input", "graph blocks", "decoders", "SA estimator")


# -- the stream ----------------------------------------------------------------------------
def synthetic_tracks(n_agents: int, seconds: float, hz: float = 10.0, seed: int = 0):
    """Raw tracks (polars): ``n_agents`` agents observed at ``hz`` for ``seconds`` (see the module docstring)."""
    import polars as pl

    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * hz)) / hz
    ped = np.arange(n_agents) % 3 == 0
    speed = np.where(ped, rng.uniform(1.0, 1.8, n_agents), rng.uniform(3.0, 10.0, n_agents))
    h0 = rng.uniform(-np.pi, np.pi, n_agents)
    yaw = rng.uniform(-0.1, 0.1, n_agents)  # rad/s
    heading = h0[None] + yaw[None] * t[:, None]  # (F, A)
    vx, vy = speed * np.cos(heading), speed * np.sin(heading)
    x = rng.uniform(0, 60, n_agents)[None] + np.cumsum(vx, 0) / hz
    y = rng.uniform(0, 60, n_agents)[None] + np.cumsum(vy, 0) / hz
    F = len(t)
    return pl.DataFrame({"track_id": np.tile([f"a{i:03d}" for i in range(n_agents)], F),
                         "agent_type": np.tile(np.where(ped, "pedestrian", "car"), F),
                         "t": np.repeat(t, n_agents), "x": x.ravel(), "y": y.ravel(), "vx": vx.ravel(),
                         "vy": vy.ravel(), "heading": heading.ravel()})


def random_pair(batches: list[dict], seed: int = 0):
    """A fixed random predictor + SA module at a trained model's scales (fitted on ``batches``), frozen."""
    from satp.engine.frozen import build_adapter, freeze
    from satp.engine.runners import predict_with_sa
    from satp.models.grip import GripConfig
    from satp.models.sa import SAConfig, SAModule

    torch.manual_seed(seed)
    adapter = build_adapter(GripConfig(num_node=META["max_agents"], max_hop=META["max_hop"], future=META["future"]),
                            META["neighbor_radius"], META["max_hop"])
    module = SAModule(SAConfig(feature_dim=64, history=META["history"], future=META["future"]))
    model = adapter.model
    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    with torch.no_grad():
        for bn in bns:  # cumulative statistics over every window of the stream
            bn.reset_running_stats()
            bn.momentum = None
        model.train()
        for b in batches:
            x, A, _ = adapter.inputs(b)
            model.encode(x, A)
        for bn in bns:
            bn.momentum = 0.1
    freeze(adapter, torch.device("cpu"))
    freeze(module, torch.device("cpu"))
    if not batches:
        return adapter, module
    with torch.inference_mode():
        feats, preds = [], []
        for b in batches:
            out, _ = predict_with_sa(adapter, module, b, "target")
            feats.append(out.feature)
            preds.append(out.pred_rel)
        f, p = torch.cat(feats), torch.cat(preds)
        # label scale: the error a predictor makes at these speeds, ~1 m (the smoke run's val ADE is 0.97 m)
        module.fit_normalisation(f, p, torch.ones(len(p), p.shape[1], 1))
    return adapter, module


# -- arithmetic -----------------------------------------------------------------------------
class _RecordProducts(TorchDispatchMode):
    """Records every operator that FlopCounterMode counts (matmuls, convolutions) with its arguments."""

    def __init__(self):
        super().__init__()
        self.ops = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func.overloadpacket in flop_registry:
            spec = lambda a: ("T", tuple(a.shape), a.dtype) if isinstance(a, torch.Tensor) else a  # noqa: E731
            self.ops.append((func, [spec(a) for a in args], {k: spec(v) for k, v in kwargs.items()}))
        return func(*args, **kwargs)


def count_flops(fn) -> int:
    fc = FlopCounterMode(display=False)
    with fc, torch.inference_mode():
        fn()
    return int(fc.get_total_flops())


def gemm_rate(n: int = 1024, reps: int = 1, rounds: int = 10) -> float:
    """Sustained float32 GEMM rate (FLOP/s) of one n x n x n product, best of ``rounds`` rounds of ``reps``
    (short rounds: on a loaded machine the best one is the one the scheduler left alone)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = 0.0
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(reps):
            a @ b
        best = max(best, 2 * n ** 3 * reps / (time.perf_counter() - t0))
    return best


def replay_products(fn) -> tuple[int, callable]:
    """(FLOPs, replay): the matmuls and convolutions ``fn`` runs, replayed alone on random operands."""
    rec = _RecordProducts()
    with rec, torch.inference_mode():
        fn()
    g = torch.Generator().manual_seed(0)
    make = lambda a: torch.randn(a[1], generator=g, dtype=a[2]) if isinstance(a, tuple) and a[:1] == ("T",) else a  # noqa: E731
    calls = [(f, [make(a) for a in args], {k: make(v) for k, v in kw.items()}) for f, args, kw in rec.ops]

    def replay():
        for f, args, kw in calls:
            f(*args, **kw)

    return count_flops(replay), replay


def timed(fn, reps: int = 1) -> float:
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) * 1e3 / reps


# -- the model call piece by piece ----------------------------------------------------------
def piece_fns(adapter, module, plan, batch: dict) -> dict:
    """name -> a call of that piece on ``batch`` with the previous pieces' outputs precomputed (predict_with_sa's
    own functions, :mod:`satp.engine.runners`)."""
    from satp.engine.runners import sa_decoders, sa_estimate, sa_graph_input

    model = adapter.model
    with torch.inference_mode():
        x, A, idx = sa_graph_input(adapter, batch, "target", plan)
        feat = plan.features(x, A, idx)
        outs = sa_decoders(model, module, feat, x, idx, plan)
    from satp.models.sa import step_estimates

    label = module.cfg.label
    return {"graph input": lambda: sa_graph_input(adapter, batch, "target", plan),
            "graph blocks": lambda: plan.features(x, A, idx),
            "decoders": lambda: sa_decoders(model, module, feat, x, idx, plan),
            "SA estimator": lambda: step_estimates(sa_estimate(model, module, outs, batch, idx, plan)[1], label)}


def _stream_pass(p, frames, pieces_of, model_ms, piece_ms, step_ms, agents) -> None:
    """Stream ``frames`` once; per predicting frame, also time the model call and each piece on its window."""
    p.reset()
    for fr in frames:
        t0 = time.perf_counter()
        r = p.step(fr)
        dt = (time.perf_counter() - t0) * 1e3
        if not r.n:
            continue
        step_ms.append(dt)
        agents.append(r.n)
        b = p.last_batch
        with torch.inference_mode():
            model_ms.append(timed(lambda: p.method.fn(b)))
            for k, f in pieces_of(b).items():
                piece_ms[k].append(timed(f))


def latency(args) -> dict:
    from satp.engine.frozen import load_predictor, load_sa
    from satp.online import SelfAwarePredictor
    from satp.online.methods import sa_method
    from satp.online.replay import raw_frames
    from satp.engine.runners import inference_plan

    frames = raw_frames(synthetic_tracks(args.agents, args.seconds))
    if args.run:
        from satp.contracts.methods import SA_DEFAULT

        adapter, pmeta = load_predictor(args.run, "cpu")
        module = load_sa(args.run, args.variant or SA_DEFAULT, "cpu")
        meta = dict(pmeta["windows_meta"])
        source = f"trained run {args.run}"
    else:
        # windows of the stream for the scales: any frozen pair gives the same inputs
        meta = dict(META)
        probe = SelfAwarePredictor(sa_method(*random_pair([], args.seed), "concat-lstm-distance"), meta)
        batches = []
        for fr in frames:
            if probe.step(fr).n:
                batches.append(probe.last_batch)
        adapter, module = random_pair(batches, args.seed)
        source = f"fixed random predictor + SA (seed {args.seed}) at the stream's scales"
    method = sa_method(adapter, module, args.variant or "concat-lstm-distance")
    p = SelfAwarePredictor(method, meta)
    plan = inference_plan(adapter, module)
    pieces_of = lambda b: piece_fns(adapter, module, plan, b)  # noqa: E731

    # one predicting frame for the FLOPs and the product shapes
    p.reset()
    batch = next(p.last_batch for fr in frames if p.step(fr).n)
    flops = count_flops(lambda: method.fn(batch))
    piece_flops = {k: count_flops(f) for k, f in pieces_of(batch).items()}
    model_flops, replay = replay_products(lambda: method.fn(batch))

    step_ms, model_ms, agents = [], [], []
    piece_ms = {k: [] for k in PIECES}
    g1024, gmodel = [], []
    _stream_pass(p, frames[: len(frames) // 4], pieces_of, [], {k: [] for k in PIECES}, [], [])  # warm-up
    for _ in range(args.repeats):  # interleaved: the machine's load hits every measurement alike
        g1024.append(gemm_rate(args.gemm_n))
        replay()
        gmodel.append(model_flops / (min(timed(replay) for _ in range(args.replays)) / 1e3))
        _stream_pass(p, frames, pieces_of, model_ms, piece_ms, step_ms, agents)
    rate, rate_model = statistics.median(g1024), statistics.median(gmodel)
    floor = flops / rate * 1e3
    p10, p50, p99 = (float(v) for v in np.percentile(step_ms, [10, 50, 99]))
    m50 = float(np.median(model_ms))
    pieces = {}
    for k in PIECES:
        ms = float(np.median(piece_ms[k]))
        fl = piece_flops[k]
        pieces[k] = {"p50_ms": ms, "p10_ms": float(np.percentile(piece_ms[k], 10)), "flops": fl,
                     "floor_ms": fl / rate * 1e3, "ratio": ms / (fl / rate * 1e3) if fl else None}
    pieces["online"] = {"p50_ms": p50 - m50, "p10_ms": p10 - float(np.percentile(model_ms, 10)), "flops": 0,
                        "floor_ms": 0.0, "ratio": None}
    return {"source": source, "agents": float(np.mean(agents)), "frames": len(frames), "predicting": len(step_ms),
            "flops": flops, "gemm_gflops": rate / 1e9, "gemm_gflops_model": rate_model / 1e9,
            "floor_ms": floor, "floor_model_ms": flops / rate_model * 1e3,
            "p50_ms": p50, "p99_ms": p99, "p50_ratio": p50 / floor, "p99_over_p50": p99 / p50,
            "p10_ms": p10, "p10_ratio": p10 / floor,
            "model_p50_ms": m50, "model_p10_ms": float(np.percentile(model_ms, 10)), "model_ratio": m50 / floor,
            "pieces": pieces}


# -- training -------------------------------------------------------------------------------
def training(args) -> dict:
    """satp's training loop (fit, one epoch) against GRIP++'s computation, samples/s, interleaved."""
    from bench_predictor import padded_windows, train_throughput

    from satp.contracts.window_store import WindowStore
    from satp.engine.batches import batch_loss, gather_batch
    from satp.engine.frozen import build_adapter
    from satp.engine.training import IndexDataset, TrainConfig, fit
    from satp.models.grip import GripConfig

    bs, steps = args.train_batch, args.train_steps
    n = bs * (steps + 2)
    ours, grip, enc = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        store = WindowStore(padded_windows(Path(tmp), n))
        ids = np.arange(n)
        torch.manual_seed(0)
        adapter = build_adapter(GripConfig(), 15.0, 2)
        loss_fn = lambda net, b: batch_loss(adapter.through(net), gather_batch(store, b))  # noqa: E731  (train_predictor's)
        cfg = TrainConfig(epochs=1, batch_size=bs, seed=0)
        warm = IndexDataset(ids[: 2 * bs])
        for r in range(args.repeats):
            out = Path(tmp) / f"fit{r}"
            fit(adapter.model, warm, loss_fn, lambda m: {"val_ade": 0.0}, out / "warm", cfg, metric="val_ade",
                quiet=True)
            res = fit(adapter.model, IndexDataset(ids[2 * bs:]), loss_fn, lambda m: {"val_ade": 0.0}, out, cfg,
                      metric="val_ade", quiet=True)
            h = res["history"][-1]
            ours.append(h["samples"] / h["seconds"])
            grip.append(train_throughput(adapter, store, ids, bs, steps, all_slots=True, grip_order=True))
            enc.append(encoder_throughput(adapter, store, ids[2 * bs:], bs))
        f_ours, f_grip = train_flops(adapter, store, ids[:bs], loss_fn)
    o, g, e = statistics.median(ours), statistics.median(grip), statistics.median(enc)
    return {"train_sps": o, "train_sps_gripp": g, "train_ratio": o / g, "train_batch": bs, "train_steps": steps,
            "train_gflop_batch": f_ours / 1e9, "train_gflop_batch_gripp": f_grip / 1e9,
            "train_flop_ratio": f_grip / f_ours, "train_sps_encoder": e, "train_ratio_encoder_bound": e / g}


def encoder_throughput(adapter, store, ids: np.ndarray, bs: int) -> float:
    """Samples/s of satp's graph encoder alone in training (``GripPredictor.encode``, forward + backward, its
    BatchNorm in train mode) on the batches of ``ids``, their inputs built outside the clock. Over GRIP++'s
    samples/s this bounds ``train_ratio``: what satp's loop would reach if everything but the encoder (the
    decoders, the loss, the graph, the optimiser step) took no time, the encoder being the same operators
    (oneDNN convolutions, ``bmm`` aggregation) as GRIP++'s computation's."""
    from satp.engine.batches import gather_batch

    model = adapter.model
    model.train()
    inputs = [adapter.inputs(gather_batch(store, ids[i:i + bs]))[:2] for i in range(0, len(ids), bs)]
    model.encode(*inputs[0]).sum().backward()  # warm-up
    t0 = time.perf_counter()
    for x, A in inputs:
        model.encode(x, A).sum().backward()
    dt = time.perf_counter() - t0
    model.zero_grad(set_to_none=True)
    return len(ids) / dt


def train_flops(adapter, store, ids: np.ndarray, loss_fn) -> tuple[int, int]:
    """FLOPs (matmuls, convolutions; ``FlopCounterMode``) of one training step's forward + backward on the batch
    ``ids``: satp's loss (``loss_fn``, as ``fit`` calls it) and GRIP++'s computation (``bench_predictor``). Their
    ratio is what satp's loop would gain at GRIP++'s arithmetic rate: the work it skips."""
    from bench_predictor import step_loss

    from satp.engine.batches import gather_batch
    from satp.models.grip import ConvTemporalGraphical

    def flops(fn) -> int:
        fc = FlopCounterMode(display=False)
        with fc:
            fn().backward()
        adapter.model.zero_grad(set_to_none=True)
        return int(fc.get_total_flops())

    adapter.train()
    ours = flops(lambda: loss_fn(adapter.model, torch.from_numpy(ids)))
    own = ConvTemporalGraphical.forward
    ConvTemporalGraphical.forward = ConvTemporalGraphical.conv_first
    try:
        grip = flops(lambda: step_loss(adapter, gather_batch(store, ids), all_slots=True))
    finally:
        ConvTemporalGraphical.forward = own
    return ours, grip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--agents", type=int, default=17)
    ap.add_argument("--seconds", type=float, default=60.0, help="stream length (s at 10 Hz; 2 Hz predicting)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gemm-n", type=int, default=1024)
    ap.add_argument("--replays", type=int, default=20, help="timings of the model's products replayed (best)")
    ap.add_argument("--run", type=Path, default=None, help="a trained RUN_DIR instead of the random model")
    ap.add_argument("--variant", default=None)
    ap.add_argument("--train", action="store_true", help="also the training throughput ratio")
    ap.add_argument("--train-batch", type=int, default=32)
    ap.add_argument("--train-steps", type=int, default=6)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--tiny", action="store_true", help="tiny sizes (for the test; the numbers mean nothing)")
    a = ap.parse_args()
    if a.tiny:
        a.agents, a.seconds, a.repeats, a.gemm_n, a.replays, a.train_batch, a.train_steps = 3, 4.0, 1, 64, 2, 2, 1
    torch.set_num_threads(a.threads)
    load0 = os.getloadavg()
    res = {"threads": a.threads, "torch": torch.__version__, "cores": os.cpu_count(), **latency(a)}
    if a.train:
        res.update(training(a))
    load1 = os.getloadavg()
    res["loadavg"] = [round(load0[0], 2), round(load1[0], 2)]
    try:
        res["commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                       text=True, check=False).stdout.strip() or None
    except OSError:
        res["commit"] = None
    if a.json:
        print(json.dumps(res))
        return
    print(f"{res['source']}; {res['agents']:.1f} agents, {res['predicting']} predicting frames of {res['frames']} "
          f"raw (x{a.repeats}); cpu, {a.threads} threads, torch {res['torch']}, commit {res['commit']}; "
          f"load average {res['loadavg'][0]} -> {res['loadavg'][1]} ({res['cores']} cores)")
    print(f"frame: {res['flops'] / 1e6:.1f} MFLOP (matmuls, convolutions); float32 GEMM {res['gemm_gflops']:.1f} "
          f"GFLOP/s at {a.gemm_n}^3, {res['gemm_gflops_model']:.1f} GFLOP/s at the model's own shapes; "
          f"floor {res['floor_ms']:.2f} ms ({res['floor_model_ms']:.2f} ms at the model's shapes)")
    print(f"step, predicting frames: p50 {res['p50_ms']:.2f} ms, p99 {res['p99_ms']:.2f} ms; "
          f"p50 / floor = {res['p50_ratio']:.2f}x (target <= 2), p99 / p50 = {res['p99_over_p50']:.2f} (target <= 1.5)")
    print(f"  p10 {res['p10_ms']:.2f} ms = {res['p10_ratio']:.2f}x floor (the frames the scheduler left alone)")
    print(f"model call p50 {res['model_p50_ms']:.2f} ms = {res['model_ratio']:.2f}x floor, "
          f"p10 {res['model_p10_ms']:.2f} ms")
    for k, v in res["pieces"].items():
        r = f"{v['ratio']:6.2f}x" if v["ratio"] else "     -"
        print(f"  {k:13s} p50 {v['p50_ms']:6.2f} ms (p10 {v['p10_ms']:6.2f})  {v['flops'] / 1e6:6.1f} MFLOP  "
              f"floor {v['floor_ms']:5.2f} ms  {r}")
    if a.train:
        print(f"training: satp {res['train_sps']:.1f} samples/s, GRIP++'s computation {res['train_sps_gripp']:.1f} "
              f"samples/s: {res['train_ratio']:.2f}x (target >= 4); work per batch of {res['train_batch']} "
              f"{res['train_gflop_batch']:.2f} vs {res['train_gflop_batch_gripp']:.2f} GFLOP: "
              f"{res['train_flop_ratio']:.2f}x")
        print(f"  the graph encoder alone (forward + backward): {res['train_sps_encoder']:.1f} samples/s, "
              f"{res['train_ratio_encoder_bound']:.2f}x GRIP++'s: train_ratio's bound with everything else free")


if __name__ == "__main__":
    main()

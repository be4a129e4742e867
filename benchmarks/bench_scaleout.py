"""Wall time of ingest + resample + build-windows on the scale-out backends (satp.parallel).

Writes a synthetic SinD-layout load once (not timed), then, for each
configuration -- local 1 process (today's serial path), local 2 processes, a
Dask LocalCluster of 2 worker processes, Ray with 2 CPUs -- runs the three data
stages into a fresh DATA_DIR and prints the wall time and its ratio to the
1-process time. Every configuration runs ``--repeat`` times (rounds: all
configurations, then again), because this machine is shared and timings are
noisy. The engines' start-up (LocalCluster, ray.init) is timed separately:
the chain times reuse a started engine, as a pipeline run would; the CLI, which
starts one per command, pays the start-up once per stage. Outputs of every run
are checked byte-identical to the serial run.

    .venv/bin/python benchmarks/bench_scaleout.py --records 23 --minutes 15 --repeat 2
    .venv/bin/python benchmarks/bench_scaleout.py --ddp --records 4 --minutes 5 --repeat 2

``--ddp``: one predictor epoch (satp.engine.training.fit, the GRIP++ predictor)
on 1 process (all cores' torch threads, and 1 thread) vs 2 DistributedDataParallel
processes (gloo, CPU, cores / 2 threads each), the same global batch.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path


def chain(raw: Path, data: Path, backend: str, workers: int) -> float:
    from satp.data.ingest import ingest_sind
    from satp.data.resample import resample
    from satp.data.windows import build_windows

    t = time.perf_counter()
    ingest_sind(raw, data, backend=backend, workers=workers)
    resample(data, backend=backend, workers=workers)
    build_windows(data, splits={"mode": "time_block", "block_s": 30.0}, require_splits=(), backend=backend,
                  workers=workers)
    return time.perf_counter() - t


def digest(data: Path) -> dict[str, str]:
    from satp.io import file_hash

    skip = {"build_report.json"}
    return {p.relative_to(data).as_posix(): file_hash(p) for p in sorted(data.rglob("*"))
            if p.is_file() and not p.name.startswith(".satp.lock") and p.name not in skip
            }


def _predictor_epoch(rank: int, world: int, init: str, data: str, out: str, batch_size: int, result: str,
                     threads: int) -> None:
    """One predictor epoch through satp.engine.training.fit on ``world`` processes (gloo); rank 0 saves the time."""
    import torch

    if world > 1:
        import torch.distributed as dist

        dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    torch.set_num_threads(threads)
    from satp.contracts.window_store import WindowStore
    from satp.engine.batches import batch_loss, evaluate, gather_batch, split_ids, windows_path
    from satp.engine.frozen import build_adapter, grip_config_for
    from satp.engine.training import IndexDataset, TrainConfig, fit, seed_everything

    store = WindowStore(windows_path(data))
    cfg = grip_config_for(store.meta, None)
    radius, hop = float(store.meta["neighbor_radius"]), int(store.meta["max_hop"])
    seed_everything(0)
    adapter = build_adapter(cfg, radius, hop)
    val_ids = split_ids(store, "val")

    def loss_fn(model, ids):  # the forward runs through the model fit passes (the DDP wrapper under torchrun)
        return batch_loss(adapter.through(model), gather_batch(store, ids))

    def val_fn(_model):
        r = evaluate(adapter, store, val_ids, batch_size=max(64, batch_size))
        return {"val_ade": r["ade"], "val_fde": r["fde"]}

    t = time.perf_counter()
    res = fit(adapter.model, IndexDataset(split_ids(store, "train")), loss_fn, val_fn, out,
              TrainConfig(epochs=1, batch_size=batch_size), metric="val_ade", quiet=True)
    wall = time.perf_counter() - t
    if rank == 0:
        h = res["history"][0]
        Path(result).write_text(json.dumps({"wall_s": wall, "train_s": h["seconds"], "train_loss": h["train_loss"],
                                            "val_ade": h["val_ade"], "samples": h["samples"]}))
    if world > 1:
        torch.distributed.destroy_process_group()


def bench_ddp(args) -> None:
    import torch.multiprocessing as mp

    import satp.io
    from satp.data.synth import synth_sind

    satp.io.git_commit = lambda: "bench"
    root = Path(tempfile.mkdtemp(prefix="bench_ddp_"))
    synth_sind(root / "raw", records=args.records, minutes=args.minutes, seed=7)
    chain(root / "raw", root / "data", "local", 1)
    print(f"load: {args.records} records x {args.minutes:g} min; one predictor epoch, batch {args.batch_size}")
    rows = []
    cores = len(os.sched_getaffinity(0))
    for r in range(args.repeat):
        for world, threads in ((1, cores), (1, 1), (2, max(1, cores // 2))):
            tag = f"{world}-{threads}-{r}"
            res = root / f"res-{tag}.json"
            t = time.perf_counter()
            mp.spawn(_predictor_epoch, args=(world, f"file://{root}/pg-{tag}", str(root / "data"),
                                             str(root / f"run-{tag}"), args.batch_size, str(res), threads),
                     nprocs=world, join=True)
            out = json.loads(res.read_text())
            out["spawn_wall_s"] = time.perf_counter() - t
            rows.append((r, f"{world} proc x {threads} thread", out))
            print(f"round {r + 1} {world} process(es) x {threads} torch thread(s): train {out['train_s']:.2f} s (epoch incl. val "
                  f"{out['wall_s']:.2f} s, with process start {out['spawn_wall_s']:.2f} s), train_loss "
                  f"{out['train_loss']:.4f}, val_ade {out['val_ade']:.4f}, {out['samples']} samples", flush=True)
    first = rows[0][1]
    base = [o["train_s"] for _, w, o in rows if w == first]
    base = sum(base) / len(base)
    for r, w, o in rows:
        print(f"run {r + 1} {w}: train {o['train_s']:.2f} s, ratio vs {first} {base / o['train_s']:.2f}")
    shutil.rmtree(root, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--records", type=int, default=8)
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--configs", default="local1,local2,dask2,ray2")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument("--ddp", action="store_true", help="time one predictor epoch on 1 vs 2 DDP processes instead")
    ap.add_argument("--batch-size", type=int, default=32)
    args = ap.parse_args()
    if args.ddp:
        return bench_ddp(args)

    import satp.io
    from satp.data.synth import synth_sind

    # manifests record the checkout's HEAD (not part of any key); other engineers commit meanwhile, and
    # tracks_2hz/manifest.json is hashed into the windows' input hash: pin it so runs stay comparable
    satp.io.git_commit = lambda: "bench"

    root = Path(tempfile.mkdtemp(prefix="bench_scaleout_"))
    t = time.perf_counter()
    synth_sind(root / "raw", records=args.records, minutes=args.minutes, seed=7)
    raw_mb = sum(p.stat().st_size for p in (root / "raw").rglob("*.csv")) / 1e6
    print(f"load: {args.records} SinD-layout records x {args.minutes:g} min, {raw_mb:.0f} MB of CSV "
          f"(synth {time.perf_counter() - t:.1f} s, not timed)")
    configs = args.configs.split(",")
    times: dict[str, list[float]] = {c: [] for c in configs}
    startup: dict[str, list[float]] = {}
    ref = None
    for r in range(args.repeat):
        for c in configs:
            backend, workers = c.rstrip("0123456789"), int(c[len(c.rstrip("0123456789")):])
            data = root / f"data-{c}-{r}"
            if backend == "dask":
                import distributed

                t = time.perf_counter()
                cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                                   dashboard_address=None)
                client = distributed.Client(cluster)
                startup.setdefault(c, []).append(time.perf_counter() - t)
                try:
                    times[c].append(chain(root / "raw", data, backend, workers))
                finally:
                    client.close()
                    cluster.close()
            elif backend == "ray":
                import ray

                t = time.perf_counter()
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, configure_logging=False)
                startup.setdefault(c, []).append(time.perf_counter() - t)
                try:
                    times[c].append(chain(root / "raw", data, backend, workers))
                finally:
                    ray.shutdown()
            else:
                times[c].append(chain(root / "raw", data, backend, workers))
            d = digest(data)
            ref = ref or d
            assert d == ref, f"{c}: outputs differ from the first run: {[k for k in d if d[k] != ref.get(k)]}"
            print(f"round {r + 1} {c:7s} {times[c][-1]:7.2f} s", flush=True)
            shutil.rmtree(data)
    base = sum(times[configs[0]]) / len(times[configs[0]])
    print(f"\n{'config':8s} " + " ".join(f"run{i + 1:d} s  ratio" for i in range(args.repeat)) + "   engine start s")
    for c in configs:
        cells = " ".join(f"{t:6.2f} {base / t:6.2f}" for t in times[c])
        st = " ".join(f"{s:.1f}" for s in startup.get(c, []))
        print(f"{c:8s} {cells}   {st}")
    print(f"(ratio = mean {configs[0]} time / this time; > 1 is faster than {configs[0]})")
    if args.json:
        args.json.write_text(json.dumps({"records": args.records, "minutes": args.minutes, "times": times,
                                         "startup": startup}, indent=2))
    shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()

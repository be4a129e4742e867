"""Benchmark (not a test): ``SelfAwarePredictor.step`` of this tree against another commit's, interleaved in one process.

On a loaded machine two separate runs of ``roofline.py`` differ by more than most changes; this
times both versions alternately (random order per frame) on the same frames and the same frozen
weights, so the load hits both alike. The other commit's ``satp`` package is extracted with
``git archive`` into a temporary folder as ``satp_base`` (its imports rewritten), built from this
tree's random GRIP++ predictor + SA module (``roofline.random_pair``, by state dict), and both run
through their own inference plans. Prints p10 / p50 / p99 of both over the predicting frames, the
ratios new / base and the largest difference of their outputs.

Usage: python benchmarks/ab_step.py [--base bee1d60] [--repeats 8] [--seconds 20] [--agents 17] [--threads 1]
"""

from __future__ import annotations

import argparse
import random
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def extract(commit: str, dest: Path) -> None:
    """``satp`` at ``commit`` as the package ``dest / satp_base``."""
    tar = subprocess.run(["git", "archive", commit, "satp"], cwd=ROOT, capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=tar, check=True)
    (dest / "satp").rename(dest / "satp_base")
    for f in (dest / "satp_base").rglob("*.py"):
        s = f.read_text()
        f.write_text(re.sub(r"\bsatp\.", "satp_base.", re.sub(r"\b(from|import) satp\b", r"\1 satp_base", s)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 epilog="example: python benchmarks/ab_step.py --base bee1d60 --repeats 8")
    ap.add_argument("--base", default="HEAD~1")
    ap.add_argument("--repeats", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--agents", type=int, default=17)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    import roofline as R

    from satp.online import SelfAwarePredictor
    from satp.online.methods import sa_method
    from satp.online.replay import raw_frames

    tmp = tempfile.TemporaryDirectory()
    extract(a.base, Path(tmp.name))
    sys.path.insert(0, tmp.name)
    from satp_base.engine.frozen import build_adapter, freeze
    from satp_base.engine.runners import inference_plan
    from satp_base.models.grip import GripConfig
    from satp_base.models.sa import SAConfig, SAModule
    from satp_base.online import SelfAwarePredictor as BaseSAP
    from satp_base.online.methods import sa_method as base_sa_method

    frames = raw_frames(R.synthetic_tracks(a.agents, a.seconds))
    meta = dict(R.META)
    probe = SelfAwarePredictor(sa_method(*R.random_pair([], 0), "concat-lstm-distance"), meta)
    batches = [probe.last_batch for fr in frames if probe.step(fr).n]
    adapter, module = R.random_pair(batches, 0)
    new = SelfAwarePredictor(sa_method(adapter, module, "concat-lstm-distance"), meta)
    b_adapter = build_adapter(GripConfig(num_node=meta["max_agents"], max_hop=meta["max_hop"], future=meta["future"]),
                              meta["neighbor_radius"], meta["max_hop"])
    b_adapter.load_state_dict(adapter.state_dict())
    b_module = SAModule(SAConfig(feature_dim=64, history=meta["history"], future=meta["future"]))
    b_module.load_state_dict(module.state_dict())
    freeze(b_adapter, torch.device("cpu"))
    freeze(b_module, torch.device("cpu"))
    if inference_plan(b_adapter, b_module) is None:
        raise SystemExit("the base commit builds no inference plan for this pair")
    base = BaseSAP(base_sa_method(b_adapter, b_module, "concat-lstm-distance"), dict(meta))
    ms = {"base": [], "new": []}
    d_pred = d_est = 0.0
    for rep in range(a.repeats + 1):  # the first pass warms both up (TorchScript)
        base.reset()
        new.reset()
        for fr in frames:
            order = ["base", "new"]
            random.shuffle(order)
            res = {}
            for k in order:
                p = base if k == "base" else new
                t0 = time.perf_counter()
                res[k] = p.step(fr)
                dt = (time.perf_counter() - t0) * 1e3
                if res[k].n and rep:
                    ms[k].append(dt)
            if res["new"].n:
                if not np.array_equal(res["base"].track_id, res["new"].track_id):
                    raise SystemExit(f"different agents reported at t = {fr['t'][0]}")
                d_pred = max(d_pred, float(np.abs(res["base"].pred - res["new"].pred).max()))
                d_est = max(d_est, float(np.abs(res["base"].est - res["new"].est).max()))
    o, n = np.array(ms["base"]), np.array(ms["new"])
    q = np.percentile
    print(f"step, predicting frames (n = {len(o)}), base {a.base} / this tree: p10 {q(o, 10):.2f} / {q(n, 10):.2f} ms, "
          f"p50 {q(o, 50):.2f} / {q(n, 50):.2f} ms, p99 {q(o, 99):.2f} / {q(n, 99):.2f} ms; ratio new / base: p10 "
          f"{q(n, 10) / q(o, 10):.3f}, p50 {q(n, 50) / q(o, 50):.3f}; max |new - base| pred {d_pred:.1e} m, "
          f"est {d_est:.1e} m")


if __name__ == "__main__":
    main()

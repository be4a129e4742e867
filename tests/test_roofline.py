"""benchmarks/roofline.py --json: one parseable JSON object with the issue-33 keys (tiny sizes; nothing timed)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_roofline_json_has_the_keys():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "roofline.py"), "--tiny", "--json", "--train",
                          "--threads", "1"], capture_output=True, text=True, env=env, cwd=ROOT, timeout=1800)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = [ln for ln in out.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, out.stdout[-2000:]  # one JSON object, nothing else on stdout
    r = json.loads(lines[0])
    for k in ("flops", "gemm_gflops", "gemm_gflops_model", "floor_ms", "p50_ms", "p99_ms", "p50_ratio", "train_ratio",
              "pieces", "loadavg"):
        assert k in r, k
    assert set(r["pieces"]) == {"graph input", "graph blocks", "decoders", "SA estimator", "online"}
    assert r["agents"] == 3.0 and r["threads"] == 1
    # the counted arithmetic is the pieces' arithmetic: every product of the model call is in one piece
    assert r["flops"] == sum(v["flops"] for v in r["pieces"].values())
    assert r["flops"] > 0 and r["floor_ms"] > 0 and r["p99_ms"] >= r["p50_ms"] > 0
    assert abs(r["p50_ratio"] - r["p50_ms"] / r["floor_ms"]) < 1e-9 * r["p50_ratio"]
    assert abs(r["train_ratio"] - r["train_sps"] / r["train_sps_gripp"]) < 1e-9 * r["train_ratio"]
    # GRIP++'s computation decodes every slot and convolves before it aggregates: more work than satp's loop
    assert r["train_gflop_batch_gripp"] > r["train_gflop_batch"] > 0
    assert abs(r["train_flop_ratio"] - r["train_gflop_batch_gripp"] / r["train_gflop_batch"]) < 1e-9 * r["train_flop_ratio"]
    # the encoder-only bound: satp's graph encoder alone, over GRIP++'s samples/s
    assert r["train_sps_encoder"] > 0
    assert abs(r["train_ratio_encoder_bound"] - r["train_sps_encoder"] / r["train_sps_gripp"]) < \
        1e-9 * r["train_ratio_encoder_bound"]

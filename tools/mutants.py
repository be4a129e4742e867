#!/usr/bin/env python
"""Mutation check: plant known bugs one at a time and check that the tests catch each (``make mutants``).

Every entry of :data:`MUTANTS` below is one planted bug: the file, an exact
snippet of its source, the replacement, and the test files that must catch
it. The snippet must occur exactly once in the file; when code moves or is
reworded the script stops before running anything and names the entries to
update (edit the list, it is plain data).

The working tree is never modified: the repository is copied once to a
temporary folder (without .venv, .git, runs and caches) and each bug is
planted in that copy, whose tests then run with ``PYTHONPATH`` pointing at
it (the interpreter is this one, e.g. ``.venv/bin/python``, so the installed
dependencies are used). The unmodified copy's tests run first and must pass.
A bug is *caught* when its tests fail (pytest exit code 1) or time out; a
mutant that breaks collection or runs no test counts as not caught, so a
broken entry cannot look like a success.

Usage: ``python tools/mutants.py [NAME ...]`` (only the named entries;
``--list`` prints them). Ends with ``N of M planted bugs caught``; exit code 1
if any survived, 2 when the list or the unmodified tests are broken.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SA_REF = "tests/models/test_sa_reference.py"
BL_REF = "tests/models/test_baselines_reference.py"
MASKED = "tests/stages/test_masked_boundaries.py"
GRAPH = "tests/data/test_windows_graph.py"
BL = "tests/stages/test_baselines.py"
LOGIC = "tests/pipeline/test_logic.py"

# (name, file, exact original snippet, replacement, test files). Names marked "issue 21" are the bugs
# that survived the suite before the reference tests existed.
MUTANTS: list[tuple[str, str, str, str, tuple[str, ...]]] = [
    # -- issue 21 -------------------------------------------------------------------------------
    ("sa-fuse-order (issue 21)", "satp/models/sa.py",
     "out = torch.cat([g, p], dim=-1)", "out = torch.cat([p, g], dim=-1)", (SA_REF,)),
    ("sa-encoder-relu-removed (issue 21)", "satp/models/sa.py",
     "self.encoder = nn.Sequential(nn.Linear(c, w), nn.ReLU())", "self.encoder = nn.Sequential(nn.Linear(c, w))",
     (SA_REF,)),
    ("sa-pos-scale-multiplied (issue 21)", "satp/models/sa.py",
     "p = pred / self.pos_scale", "p = pred * self.pos_scale", (SA_REF,)),
    ("sa-distance-estimate-doubled (issue 21)", "satp/models/sa.py",
     "        return out[..., 0]\n", "        return 2 * out[..., 0]\n", (SA_REF,)),
    ("sa-loss-ignores-mask (issue 21)", "satp/models/sa.py",
     "return (d * m).sum() / m.sum().clamp(min=1.0)", "return d.mean()", (SA_REF, MASKED)),
    ("cache-unobserved-history-kept (issue 21)", "satp/engine/batches.py",
     "return torch.where(hmask[..., None], hist, 0.0).float().to(idx.device)", "return hist.float().to(idx.device)",
     (MASKED,)),
    ("entropy-determinant-plus-b2 (issue 21)", "satp/eval/uncertainty.py",
     "det = (1 + a) * (1 + c) - b**2", "det = (1 + a) * (1 + c) + b**2", (BL_REF,)),
    ("mc-dropout-first-sample (issue 21)", "satp/stages/baselines/mc_dropout.py",
     'return {"pred_rel": pos.mean(1), "idx": idx, "ent": gaussian_entropy(pos)}',
     'return {"pred_rel": pos[:, 0], "idx": idx, "ent": gaussian_entropy(pos)}', (BL_REF,)),
    ("mu-least-probable-mode (issue 21)", "satp/stages/baselines/mu.py",
     "best = prob.argmax(1)", "best = prob.argmin(1)", (BL_REF,)),
    ("mu-entropy-ape-fpe-swapped (issue 21)", "satp/stages/baselines/mu.py",
     '"mu_entropy": (ent, ent.mean(1), ent[:, -1], "mu")', '"mu_entropy": (ent, ent[:, -1], ent.mean(1), "mu")',
     (BL_REF,)),
    ("graph-radius-inclusive (issue 21)", "satp/contracts/graph.py",
     "a1 = ((dist < radius) & pair).float()", "a1 = ((dist <= radius) & pair).float()", (MASKED,)),
    ("ingest-complete-last-line-truncated (issue 21)", "satp/data/ingest/base.py",
     "if code.size and not recs.newline_end and code[-1] == 3:", "if code.size and not recs.newline_end:",
     (MASKED,)),
    ("splits-override-precedence-swapped (issue 21)", "satp/data/splits.py",
     'explicit = self.records.get(f"{ds}/{rec}", self.records.get(rec))',
     'explicit = self.records.get(rec, self.records.get(f"{ds}/{rec}"))', (MASKED,)),
    # -- self-awareness module ------------------------------------------------------------------
    ("sa-normalise-times-std", "satp/models/sa.py",
     "return (feature - self.feat_mean) / self.feat_std", "return (feature - self.feat_mean) * self.feat_std",
     (SA_REF,)),
    ("sa-final-relu-removed", "satp/models/sa.py",
     "return torch.relu(self.decoder(h)) * self.out_scale", "return self.decoder(h) * self.out_scale", (SA_REF,)),
    ("sa-out-scale-dropped", "satp/models/sa.py",
     "return torch.relu(self.decoder(h)) * self.out_scale", "return torch.relu(self.decoder(h))", (SA_REF,)),
    ("sa-first-decoder-input-one", "satp/models/sa.py",
     "zero = x.new_zeros((x.shape[0], 1, 2))", "zero = x.new_ones((x.shape[0], 1, 2))", (SA_REF,)),
    ("sa-feature-std-unbiased", "satp/models/sa.py",
     "f.std(0, unbiased=False)", "f.std(0, unbiased=True)", (SA_REF,)),
    ("sa-velocity-estimate-no-cumsum", "satp/models/sa.py",
     "return torch.linalg.vector_norm(out.cumsum(1), dim=-1)", "return torch.linalg.vector_norm(out, dim=-1)",
     (SA_REF,)),
    ("sa-score-fde-first-step", "satp/models/sa.py",
     "return est.mean(1), est[:, -1]", "return est.mean(1), est[:, 0]", (SA_REF,)),
    ("sa-velocity-label-first-step-zero", "satp/models/sa.py",
     "prepend=torch.zeros_like(p[:, :1])", "prepend=p[:, :1]", (SA_REF,)),
    ("sa-estimate-ignores-label", "satp/stages/sa.py",
     'run_module(module, b), module.cfg.label)', 'run_module(module, b), "distance")',
     (SA_REF,)),
    ("joint-sa-loss-unmasked", "satp/stages/joint.py",
     'sa_loss(est, err.detach()[..., None], mask)', 'sa_loss(est, err.detach()[..., None])', (MASKED,)),
    # -- baselines ------------------------------------------------------------------------------
    ("entropy-weights-unnormalised", "satp/eval/uncertainty.py",
     "else weights.double() / weights.double().sum(1, keepdim=True))", "else weights.double())", (BL_REF,)),
    ("mu-displacements-as-positions", "satp/stages/baselines/mu.py",
     "pos = disp.cumsum(2)  # (N, K, T, 2)", "pos = disp  # (N, K, T, 2)", (BL_REF,)),
    ("mu-entropy-unweighted", "satp/stages/baselines/mu.py",
     '"ent": gaussian_entropy(pos, prob)}', '"ent": gaussian_entropy(pos)}', (BL_REF,)),
    ("mu-nmap-sign", "satp/stages/baselines/mu.py",
     '"nmap": -prob.max(1).values.double()', '"nmap": prob.max(1).values.double()', (BL_REF,)),
    ("mc-dropout-samples-agent-major", "satp/stages/baselines/mc_dropout.py",
     "pos = disp.view(samples, N, T, 2).cumsum(2).transpose(0, 1)", "pos = disp.view(N, samples, T, 2).cumsum(2)",
     (BL_REF,)),
    ("ensemble-first-member", "satp/stages/baselines/ensemble.py",
     'return {"pred_rel": pos.mean(1), "idx": outs[0][2]', 'return {"pred_rel": pos[:, 0], "idx": outs[0][2]',
     (BL_REF,)),
    ("ensemble-mc-ape-fpe-swapped", "satp/stages/baselines/common.py",
     "return {name: (ent, ent.mean(1), ent[:, -1], name)}", "return {name: (ent, ent[:, -1], ent.mean(1), name)}",
     (BL_REF,)),
    # -- MU: semantic maneuvers (issue 15) -------------------------------------------------------
    ("mu-labels-left-right-swapped", "satp/models/mu.py",
     "d = torch.atan2(end[:, 1], end[:, 0]) - heading0.detach().double().to(dev)",
     "d = heading0.detach().double().to(dev) - torch.atan2(end[:, 1], end[:, 0])", (BL, BL_REF)),
    ("mu-labels-ignore-future-mask", "satp/models/mu.py",
     "mask.bool().to(dev)], 1)", "torch.ones_like(mask.bool()).to(dev)], 1)", (BL, BL_REF)),
    ("mu-stationary-threshold-not-scaled", "satp/models/mu.py",
     "still = path < STATIONARY_M * L.double() / T", "still = path < STATIONARY_M", (BL,)),
    ("mu-labels-no-chord", "satp/models/mu.py",
     "far = torch.linalg.vector_norm(pL[:, None] - pts, dim=-1) >= CHORD_M",
     "far = torch.linalg.vector_norm(pL[:, None] - pts, dim=-1) >= 0.0", (BL,)),
    ("mu-uturn-threshold-changed", "satp/models/mu.py",
     "UTURN_DEG = 150.0", "UTURN_DEG = 135.0", (BL,)),
    ("mu-decoders-not-conditioned", "satp/models/mu.py",
     "code[torch.arange(len(maneuver), device=feat.device), maneuver] = 1.0", "code[:, 0] = 1.0", (BL_REF,)),
    ("mu-maneuvers-agent-major", "satp/models/mu.py",
     "return disp.view(K, N, *disp.shape[1:]).transpose(0, 1), self.classifier(feat)",
     "return disp.view(N, K, *disp.shape[1:]), self.classifier(feat)", (BL_REF,)),
    ("mu-forward-first-maneuver", "satp/models/mu.py",
     "best = self.classifier(feat).argmax(1)", "best = torch.zeros_like(self.classifier(feat).argmax(1))",
     (BL_REF,)),
    ("mu-ce-on-predicted-maneuver", "satp/models/mu.py",
     "F.cross_entropy(logits[keep], labels[keep])", "F.cross_entropy(logits[keep], logits[keep].argmax(1))",
     (BL, BL_REF)),
    ("mu-loss-unmasked", "satp/models/mu.py",
     "reg = (err[keep] * mk).sum() / mk.sum()", "reg = err[keep].mean()", (BL, BL_REF)),
    ("mu-cls-hidden-not-paper-size", "satp/models/mu.py",
     "cls_hidden: int = 192", "cls_hidden: int = 64", (BL,)),
    ("mu-train-on-predicted-maneuver", "satp/stages/baselines/mu.py",
     "disp = model.decode_maneuver(feat, last, labels.clamp(min=0))",
     "disp = model.decode_maneuver(feat, last, model.classifier(feat).argmax(1))", (BL, BL_REF)),
    ("mu-heading-from-first-history-step", "satp/stages/baselines/mu.py",
     'heading0 = agent_rows(batch["features"][:, 2, -1].to(idx.device), idx)',
     'heading0 = agent_rows(batch["features"][:, 2, 0].to(idx.device), idx)', (BL, BL_REF)),
    # -- AE --------------------------------------------------------------------------------------
    ("ae-hidden-not-paper-size", "satp/models/ae.py",
     "hidden: int = 104", "hidden: int = 60", (BL,)),
    ("ae-history-not-relative", "satp/engine/batches.py",
     "return h - h[:, -1:], mask", "return h, mask", (BL_REF,)),
    ("ae-history-mask-all-observed", "satp/engine/batches.py",
     'mask = agent_rows(batch["features"][:, 3].to(dev), idx) > 0.5',
     'mask = agent_rows(batch["features"][:, 3].to(dev), idx) >= 0.0', (BL_REF,)),
    ("ae-recon-error-ignores-mask", "satp/models/ae.py",
     "return (d * m).sum(1) / m.sum(1).clamp(min=1.0)", "return d.mean(1)", (BL_REF,)),
    # -- masks, boundaries ----------------------------------------------------------------------
    ("predictor-loss-unmasked", "satp/engine/batches.py",
     "return (err * m).sum() / m.sum().clamp(min=1.0)", "return err.mean()", (MASKED,)),
    ("evaluate-fde-over-cut-futures", "satp/engine/batches.py",
     "last_ok = m[:, -1] > 0", "last_ok = m[:, -1] >= 0", (MASKED,)),
    ("graph-row-normalised", "satp/contracts/graph.py",
     "ad = within.float() * inv[:, None, :]", "ad = within.float() * inv[:, :, None]", (MASKED, GRAPH)),
    ("graph-absent-agents-paired", "satp/contracts/graph.py",
     "pair = pres[:, :, None] & pres[:, None, :]", "pair = pres[:, :, None] | pres[:, None, :]", (MASKED,)),
    ("splits-test-only-beats-explicit", "satp/data/splits.py",
     "            if explicit is not None:\n                out[(ds, rec)] = explicit\n"
     "            elif ds in self.test_only:\n                out[(ds, rec)] = \"test\"\n",
     "            if ds in self.test_only:\n                out[(ds, rec)] = \"test\"\n"
     "            elif explicit is not None:\n                out[(ds, rec)] = explicit\n", (MASKED,)),
    # -- the incremental predictors stage (issue 31) ------------------------------------------------
    ("predictors-stage-always-cleared", "satp/pipeline/runner.py",
     "if not resumable and (not stage.incremental or stage.name in force):", "if not resumable:", (LOGIC,)),
    ("predictors-stage-kept-when-forced", "satp/pipeline/runner.py",
     "if not resumable and (not stage.incremental or stage.name in force):",
     "if not resumable and not stage.incremental:", (LOGIC,)),
]

IGNORE = shutil.ignore_patterns(".venv", ".git", "runs", "__pycache__", "*.pyc", ".pytest_cache", ".hypothesis",
                                "*.egg-info")
TIMEOUT_S = 300


def check_list(root: Path, mutants: list) -> list[str]:
    """Problems with the list: files missing, snippets not found exactly once, duplicate names, no-op edits."""
    problems, names = [], set()
    for name, rel, old, new, tests in mutants:
        if name in names:
            problems.append(f"{name}: duplicate name")
        names.add(name)
        path = root / rel
        if not path.is_file():
            problems.append(f"{name}: file {rel} not found")
            continue
        n = path.read_text().count(old)
        if n != 1:
            problems.append(f"{name}: snippet occurs {n} times in {rel} (must be exactly once): {old!r}")
        if old == new:
            problems.append(f"{name}: replacement equals the snippet")
        for t in tests:
            if not (root / t).is_file():
                problems.append(f"{name}: test file {t} not found")
    return problems


def run_tests(copy: Path, tests: tuple[str, ...], env: dict) -> tuple[int | None, str, float]:
    """pytest in the copy -> (exit code or None on timeout, output, seconds)."""
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, cwd=copy, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)
        return p.returncode, p.stdout + p.stderr, time.perf_counter() - t0
    except subprocess.TimeoutExpired as e:
        out = (e.stdout or b"").decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        return None, out, time.perf_counter() - t0


def first_failure(out: str) -> str:
    m = re.search(r"^(?:FAILED|ERROR) (\S+)", out, re.M)
    return m.group(1) if m else ""


def main(argv: list[str]) -> int:
    root = Path(__file__).resolve().parents[1]
    if "--list" in argv:
        for name, rel, *_ in MUTANTS:
            print(f"{name:48s} {rel}")
        return 0
    wanted = [a for a in argv if not a.startswith("-")]
    mutants = [m for m in MUTANTS if not wanted or any(w in m[0] for w in wanted)]
    problems = check_list(root, MUTANTS)
    if problems:
        print("tools/mutants.py: the list of planted bugs is out of date:\n  " + "\n  ".join(problems), file=sys.stderr)
        return 2
    if not mutants:
        print(f"no planted bug matches {wanted}", file=sys.stderr)
        return 2
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="satp-mutants-") as tmp:
        copy = Path(tmp) / "repo"
        shutil.copytree(root, copy, ignore=IGNORE, symlinks=True)
        env = {**os.environ, "PYTHONPATH": str(copy), "PYTHONDONTWRITEBYTECODE": "1"}
        env.setdefault("OMP_NUM_THREADS", "1")
        env.setdefault("MKL_NUM_THREADS", "1")
        env.pop("PYTEST_ADDOPTS", None)
        where = subprocess.run([sys.executable, "-c", "import satp; print(satp.__file__)"], cwd=copy, env=env,
                               capture_output=True, text=True)
        if where.returncode or not Path(where.stdout.strip()).resolve().is_relative_to(copy.resolve()):
            print(f"satp does not import from the copy {copy}: {where.stdout.strip()} {where.stderr[-2000:]}",
                  file=sys.stderr)
            return 2
        all_tests = tuple(sorted({t for m in mutants for t in m[4]}))
        rc, out, secs = run_tests(copy, all_tests, env)
        if rc != 0:
            print(f"the unmodified tests fail (exit {rc}); fix them before checking mutants:\n{out[-4000:]}",
                  file=sys.stderr)
            return 2
        print(f"unmodified: {len(all_tests)} test files pass ({secs:.1f} s); planting {len(mutants)} bugs")
        survived = []
        for i, (name, rel, old, new, tests) in enumerate(mutants, 1):
            path = copy / rel
            original = path.read_text()
            try:
                path.write_text(original.replace(old, new, 1))
                rc, out, secs = run_tests(copy, tests, env)
            finally:
                path.write_text(original)
            if rc is None:
                status, detail = "caught", f"timeout after {TIMEOUT_S} s"
            elif rc == 1:
                status, detail = "caught", first_failure(out)
            elif rc == 0:
                status, detail = "SURVIVED", ""
            else:
                status, detail = "ERROR", f"pytest exit {rc} (collection error or no tests): fix the entry"
            if status != "caught":
                survived.append(name)
                if rc not in (0, None):
                    print(out[-3000:])
            print(f"[{i:2d}/{len(mutants)}] {status:8s} {name:48s} {rel:22s} {secs:5.1f} s  {detail}", flush=True)
    n, caught = len(mutants), len(mutants) - len(survived)
    print(f"total {time.perf_counter() - t_start:.0f} s")
    if survived:
        print("not caught: " + ", ".join(survived))
    print(f"{caught} of {n} planted bugs caught")
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

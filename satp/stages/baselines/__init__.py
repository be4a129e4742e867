"""The paper's baselines (Sec. IV-C): MU (NMaP, APE/FPE), MC dropout, deep ensemble, AE.

One module per baseline (``mu``, ``mc_dropout``, ``ensemble``, ``ae``), each
defining ``METHOD = Baseline(...)`` (:mod:`satp.stages.baselines.common`);
``REGISTRY`` below is the only list of them. Adding a baseline: write its
module, add it to ``REGISTRY``; training, diagnosing, the pipeline's stages
and config keys, ``satp train baseline`` / ``satp diagnose``, assessment and
calibration all read the registry (DESIGN.md: "Adding a baseline").

Every baseline is a *runner*: ``runner.fn(batch, slots)`` maps a windows batch
(:func:`satp.engine.batches.gather_batch`) to the packed outputs of the slots it
decodes (``"target"`` or ``"present"``): ``pred_rel`` (N, T_f, 2) positions
relative to the last observed position (m), ``idx`` (N,) flat slot b * V + v,
and the method's diagnostic(s). :func:`diagnose` runs a runner over the
windows and writes the ``predictions`` / ``diagnostics`` tables;
:mod:`satp.eval.bench` times the same runners on single frames.

Diagnostics (higher = larger expected error):

* ``mu_nmap``: NMaP = -max_k softmax(logits)_k over the K = 4 semantic
  maneuvers (:mod:`satp.models.mu`), one score per agent in [-1, -1/K];
  est_t = NMaP at every step, score_ade = score_fde = NMaP.
* ``mu_entropy``, ``mc_dropout``, ``ensemble``: predictive entropy of the
  (weighted) sample positions at each step (:func:`gaussian_entropy`):
  est_t = H_t, score_ade = APE = mean_t H_t, score_fde = FPE = H_{T_f}.
* ``ae``: reconstruction error of the history (mean Euclidean, m) as
  score_ade = score_fde = est_t.

Trajectories: ``mu`` = the most probable maneuver's (``mu_entropy``
weights the K maneuvers' trajectories by their probabilities); ``mc_dropout`` and
``ensemble`` = the average of the 5 samples / members; ``ae`` diagnoses the
plain predictor's trajectory.

Checkpoints: ``RUN_DIR/baselines/mu/``, ``baselines/mc_dropout/`` (config
only: it is the stage-1 predictor, trained with dropout 0.5 in its decoders),
``baselines/ensemble/member_<k>/``, ``baselines/ae/``, each with best.pt,
last.pt, train_log.jsonl and manifest.json.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from satp.commit import Commit
from satp.console import progress, say
from satp.contracts.layout import RunLayout
from satp.contracts.methods import DEFAULT_VARIANT, SEED_PREFIX, canonical, with_seed
from satp.contracts.outputs import AGENT_COLUMNS, write_diagnostics, write_predictions
from satp.contracts.paths import run_data_dir, write_run_json
from satp.contracts.window_store import WindowStore
from satp.device import resolve
from satp.engine import distributed
from satp.engine.batches import data_hash, gather_batch, to_world, windows_path
from satp.engine.runners import Runner, predictor_runner, sa_runner
from satp.engine.training import resolve_min_steps
from satp.io import git_commit
from satp.models.base import PredictorOutput
from satp.stages.baselines import ae, ensemble, mc_dropout, mu
from satp.stages.baselines.common import Baseline, TrainJob, budget
from satp.stages.baselines.mc_dropout import N_SAMPLES

#: Every baseline, in the paper's order. The only list of them.
REGISTRY: dict[str, Baseline] = {m.METHOD.name: m.METHOD for m in (mu, mc_dropout, ensemble, ae)}
TRAINABLE = tuple(REGISTRY)  # "mc-dropout" is accepted too
DIAG_METHODS = tuple(dict.fromkeys(n for b in REGISTRY.values() for n in (b.name, *b.diagnostics)))


def baseline(name: str) -> Baseline:
    """The registry entry of ``name`` (any spelling :func:`canonical` accepts); ValueError naming the choices."""
    n = canonical(name)
    for b in REGISTRY.values():
        if n == b.name or n in b.diagnostics:
            return b
    raise ValueError(f"unknown baseline {name!r}; expected one of {DIAG_METHODS}")


def available_methods(run_dir: str | Path) -> list[str]:
    """Methods with what they need in RUN_DIR (predictor first; sa variants as ``sa:<variant>``; one seed of a
    multi-seed baseline, :func:`seed_run_dir`, as ``<name>:seed<k>``)."""
    lay = RunLayout(run_dir)
    out = ["predictor"] if lay.predictor_checkpoint().exists() else []
    out += [f"sa:{p.parent.name}" for p in sorted(lay.sa_root.glob("*/best.pt")) if not p.parent.name.startswith(".")]
    for b in REGISTRY.values():
        out += [b.name] if b.checkpoints(lay) else []
        out += [f"{b.name}:{d.name}" for d in sorted(lay.baseline(b.name).glob(f"{SEED_PREFIX}*"))
                if d.is_dir() and b.checkpoints(RunLayout(d))]
    return out


def load_runner(run_dir: str | Path, method: str, device: str = "auto", plan: bool = True) -> Runner:
    """A runner by name: predictor, a baseline of ``REGISTRY`` or sa:<variant>.

    The predictor and sa:<variant> run through the frozen predictor's inference plan where one
    applies (``runner.path == "plan"``; ``plan=False``: eagerly, for the benchmark); baselines have
    none and run eagerly.
    """
    if method.startswith("sa:"):  # variant names keep their dashes
        return sa_runner(run_dir, method[3:], device, plan)
    if canonical(method) == "predictor":
        return predictor_runner(run_dir, device, plan)
    name, _, seed_variant = method.partition(":")  # <baseline>:seed<k>: that seed's run folder
    if seed_variant and canonical(name) in REGISTRY:
        return REGISTRY[canonical(name)].runner(RunLayout(run_dir).baseline(name) / seed_variant, device)
    if canonical(method) not in REGISTRY:
        raise ValueError(f"unknown method {method!r}; expected one of {sorted(['predictor', *REGISTRY])} or sa:<variant>")
    return REGISTRY[canonical(method)].runner(run_dir, device)


def train_baseline(
    name: str,
    data_dir: str | Path,
    run_dir: str | Path,
    epochs: int | None = None,
    batch_size: int | None = None,
    lr: float | None = None,
    seed: int = 0,
    device: str = "auto",
    members: int = N_SAMPLES,
    patience: int | None = None,
    step_size: int | None = None,
    min_steps: int | str | None = None,
    name_seed: bool = False,
    force: bool = False,
    quiet: bool = False,
) -> dict:
    """Train baseline ``name`` (mu, mc_dropout, ensemble, ae; ``mc-dropout`` is an alias) into RUN_DIR/baselines/<name>/.

    The training budget (epochs, batch size, lr, StepLR step in epochs, early-stopping
    patience) defaults to the stage-1 predictor's, each value overridable; ``mc_dropout`` trains nothing (it is the stage-1 predictor,
    trained with dropout 0.5 in its decoders) and records its config;
    ``ensemble`` has ``members`` GripPredictors: member 0 is the stage-1 predictor, members
    k >= 1 train with seeds 1000 (k + 1) + seed (initialisation and shuffle); ``mu``
    trains the maneuver-based MU (:mod:`satp.models.mu`: K = 4 fixed semantic
    maneuver classes labelled from the true future, so there is no number of
    modes to choose); ``ae`` needs the stage-1 predictor (frozen). ``min_steps``: at least that many
    optimiser steps per trained model (``"predictor"``: the predictor's, from its budget.json; the
    fair-budget rule, :class:`~satp.engine.training.TrainConfig`). ``name_seed``: one seed of a
    multi-seed run (``[baselines.<name>] seeds``): it trains in :func:`seed_run_dir` (its own run
    folder, whose predictor and cache are RUN_DIR's), and :func:`diagnose` with that folder,
    ``out_dir=RUN_DIR`` and ``variant="seed<k>"`` writes its tables beside the others.

    Returns {"name", "parameters" (total, predictor included), "skipped", ...}; prints the parameter count.
    """
    n = canonical(name)
    if n not in REGISTRY:
        raise ValueError(f"unknown baseline {name!r}; expected one of {TRAINABLE}")
    if distributed.launched() and n != "ensemble":
        raise ValueError(f"baseline {n} does not train data-parallel (its loss bypasses the DDP forward); "
                         "run it without torchrun (only ensemble does)")
    data_dir, run_dir = Path(data_dir), Path(run_dir)
    if name_seed:
        if n == "mc_dropout":
            raise ValueError("baseline mc_dropout trains nothing (it is the fixed stage-1 predictor): no seeds")
        run_dir = seed_run_dir(run_dir, n, seed, data_dir)
    job = TrainJob(store=WindowStore(windows_path(data_dir)), run_dir=run_dir, device=resolve(device), force=force,
                   quiet=quiet, seed=seed, members=members,
                   tcfg=budget(run_dir, epochs, batch_size, lr, seed, patience, step_size,
                               resolve_min_steps(run_dir, min_steps)))
    RunLayout(run_dir).baseline(n).mkdir(parents=True, exist_ok=True)
    result = REGISTRY[n].train(job)
    say(f"[baseline {n}] total parameters: {result['parameters']:,}")
    return {"name": n, "run_dir": str(run_dir), **result}


def seed_run_dir(run_dir: str | Path, name: str, seed: int, data_dir: str | Path) -> Path:
    """RUN_DIR/baselines/<name>/seed<k>/: the run folder one seed of baseline ``name`` trains in.

    Its ``predictor`` and ``cache`` are links to RUN_DIR's (relative; the stage-1 predictor is fixed
    across seeds), its run.json names ``data_dir``; the baseline's checkpoints go to
    ``<it>/baselines/<name>/`` as in any run. Created when missing; returns its path.
    """
    lay = RunLayout(run_dir)
    sub = lay.baseline(name) / with_seed(DEFAULT_VARIANT, seed)
    sub.mkdir(parents=True, exist_ok=True)
    for target in (lay.predictor, lay.cache):
        link = sub / target.name
        if not link.is_symlink() and not link.exists():
            link.symlink_to(Path("..") / ".." / ".." / target.name, target_is_directory=True)
    write_run_json(sub, data_dir)
    return sub


# -- diagnose ------------------------------------------------------------------------------
def _collect(runner: Runner, store: WindowStore, ids: np.ndarray, batch_size: int) -> dict[str, np.ndarray]:
    """Run a runner over the target agents of samples ``ids``; concatenated numpy outputs in (sample, slot) order."""
    parts: dict[str, list] = {}
    for s in progress(range(0, len(ids), batch_size), desc=f"diagnose {runner.method}", leave=False):
        batch = gather_batch(store, ids[s:s + batch_size])
        out = runner.fn(batch, "target")
        idx = out["idx"].cpu()
        V = batch["present"].shape[1]
        pw, gw = to_world(batch, PredictorOutput(out["pred_rel"].cpu(), out["pred_rel"], idx))
        rec = {"sample_id": batch["sample_id"].numpy()[(idx // V).numpy()], "slot": (idx % V).numpy(),
               "pred_world": pw, "gt_world": gw}
        rec.update({k: v.detach().cpu().double().numpy() for k, v in out.items() if k not in ("pred_rel", "idx")})
        for k, v in rec.items():
            parts.setdefault(k, []).append(v)
    return {k: np.concatenate(v) for k, v in parts.items()}


def _agents(store: WindowStore, sample_id: np.ndarray, slot: np.ndarray) -> pl.DataFrame:
    keys = pl.DataFrame({"sample_id": sample_id.astype(np.int64), "slot": slot.astype(np.int16)}).with_row_index("__k")
    idx = store.index.select(AGENT_COLUMNS).with_columns(pl.col("slot").cast(pl.Int16))
    out = keys.join(idx, on=["sample_id", "slot"], how="left").sort("__k")
    if out.height != keys.height or out["track_id"].null_count():
        raise ValueError(f"{store.path / 'index.parquet'}: {out['track_id'].null_count()} target agents missing")
    return out.select(AGENT_COLUMNS)


def diagnose(run_dir: str | Path, method: str, device: str = "auto", splits: tuple[str, ...] | None = None,
             batch_size: int = 64, data_dir: str | Path | None = None,
             out_dir: str | Path | None = None, variant: str = DEFAULT_VARIANT) -> dict[str, str]:
    """Write a baseline's predictions and diagnostics tables for the target agents of ``splits`` (all by default).

    ``method``: mu (also mu_nmap / mu_entropy: writes predictions ``mu`` and both
    diagnostics), mc_dropout, ensemble or ae (see the module docstring).
    ``data_dir``: whose windows (default: RUN_DIR/run.json's); ``out_dir``: the run
    folder the tables go to (default ``run_dir``; the checkpoints are always read from ``run_dir``);
    ``variant``: the tables' variant (``seed<k>`` for one seed's :func:`seed_run_dir`).
    Returns {table name: path}.
    """
    if canonical(method) not in DIAG_METHODS:
        raise ValueError(f"unknown diagnostic method {method!r}; expected one of {DIAG_METHODS}")
    spec = baseline(method)
    base = spec.name
    run_dir = Path(run_dir)
    runner = load_runner(run_dir, base, device)
    store = WindowStore(windows_path(data_dir or run_data_dir(run_dir)))
    ids = np.concatenate([store.sample_ids(s) for s in splits]) if splits else store.sample_ids()
    ids = np.sort(ids)
    r = _collect(runner, store, ids, batch_size)
    index = _agents(store, r["sample_id"], r["slot"])
    T = r["pred_world"].shape[1]
    dest = Path(out_dir) if out_dir is not None else run_dir
    meta = {"method": base, "checkpoints": runner.checkpoints, "data_hash": data_hash(store.path),
            "parameters": runner.params, "git_commit": git_commit(), "splits": list(splits or [])}
    out = {}
    # its predictions and diagnostics tables at one point (satp.commit): written into the staging folder
    with Commit(dest, f"diagnose-{base}-{variant}", stage="diagnose", of=base,
                hint=f"satp diagnose {{folder}} --method {method}") as c:
        def staged(p: Path) -> str:
            c.path(p.relative_to(c.root))
            return str(dest / p.relative_to(c.root))

        if spec.predictions:
            out[f"predictions/{base}"] = staged(write_predictions(c.root, base, variant, index, r["pred_world"],
                                                                  r["gt_world"], {**meta, **spec.extra}))
        for name, (est, ade, fde, pred_method) in spec.tables(r, T).items():
            pv = variant if pred_method == base else DEFAULT_VARIANT  # ae diagnoses the predictor's trajectory
            out[f"diagnostics/{name}"] = staged(write_diagnostics(c.root, name, variant, pred_method, pv, index,
                                                                  est, ade, fde, meta))
        c.commit()
    say(f"[diagnose {base}] {len(index)} agents, parameters {runner.params:,}")
    return out

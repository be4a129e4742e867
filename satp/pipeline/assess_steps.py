"""The steps of ``satp assess``: what each runs, reads and writes in its ``--out`` folder.

:data:`STEPS` lists them in order (ingest -> resample -> windows -> fit -> predictor -> sa ->
floors -> joint -> mu -> mc_dropout -> ensemble -> ae -> evaluate -> report). Each
:class:`Step` names the steps it depends on, its body (returning the result recorded in
``OUT/manifests/<step>.json``), its outputs (every path from :mod:`satp.contracts.layout`),
the inputs and parameters hashed into its key, and whether the trained run enables it.
The resample, windows and evaluate bodies are the pipeline's own stage bodies
(:mod:`satp.pipeline.stages`) given the trained run's settings as their config tables;
:mod:`satp.pipeline.assess` runs the table.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import polars as pl

from satp.contracts.layout import DataLayout, OutFolders, OutLayout, RunLayout
from satp.contracts.paths import record_path
from satp.io import read_json, tree_hash
from satp.pipeline.assess_fit import (SCALE_FACTOR, check_frame_rate, check_length, check_scale, ingest_notes,
                                      reference_scale, windows_scale)
from satp.pipeline.assess_run import BASELINES, DATASET_DISPLAY, TrainedRun
from satp.pipeline.stages import STAGES, Ctx, clear_outputs
from satp.stages.baselines import REGISTRY

_PIPELINE = {s.name: s.run for s in STAGES}  # the pipeline's stage bodies (resample, windows, evaluate)


@dataclass
class AssessCtx(OutFolders):
    """One assessment: the trained run, the raw recording, OUT and the settings; ``keys`` and ``results``
    fill as the steps run."""

    trained: TrainedRun
    raw: Path
    dataset: str
    out: Path
    settings: dict
    device: str
    name: str | None
    keys: dict[str, str] = field(default_factory=dict)
    results: dict[str, dict] = field(default_factory=dict)

    def rel(self, p: Path) -> str:
        return record_path(p, self.out)

    @property
    def run_layout(self) -> RunLayout:
        return RunLayout(self.run)

    @property
    def data_layout(self) -> DataLayout:
        return DataLayout(self.data)

    def stage_ctx(self) -> Ctx:
        """The pipeline's stage context for this assessment: the settings as its config tables (every
        sample in split test, no split required, outputs always rebuilt: the step key decides)."""
        s = self.settings
        config = {"resample": {**s["resample"], "force": True}, "evaluate": dict(s["evaluate"]),
                  "windows": {**s["windows"], "splits": self.splits(), "force": True, "require_splits": ()}}
        # config_path: only the ingest and predictors stages read it (not run through here)
        return Ctx(config_path=self.raw, config=config, out=self.out, report_dir=self.report, device=self.device,
                   seed=int(s["evaluate"]["seed"]))

    def splits(self) -> dict:
        return {"test_only": [self.dataset]}


@dataclass(frozen=True)
class Step:
    name: str
    deps: tuple[str, ...]
    body: Callable[[AssessCtx], dict]
    outputs: Callable[[AssessCtx], list[Path]]
    inputs: Callable[[AssessCtx], dict] = lambda c: {}
    params: Callable[[AssessCtx], dict] = lambda c: {}
    enabled: Callable[[AssessCtx], bool] = lambda c: True
    clear: Callable[[AssessCtx], list[Path]] | None = None  # default: outputs

    def to_clear(self, c: AssessCtx) -> list[Path]:
        return (self.clear or self.outputs)(c)


# -- bodies ------------------------------------------------------------------------------
def _ingest(c: AssessCtx) -> dict:
    from satp.data import ingest

    clear_outputs([c.data])
    summary = getattr(ingest, f"ingest_{c.dataset}")(c.raw, c.data)
    files = sorted(c.data_layout.tracks.glob("*/*/*.parquet"))
    unknown = sum(int((pl.read_parquet(p, columns=["agent_type"])["agent_type"] == "unknown").sum()) for p in files)
    rep = read_json(c.data_layout.ingest_report)
    recs = {k: v for k, v in rep["records"].items() if v["dataset"] == c.dataset}
    return {"records": sorted(k.split("/", 1)[1] for k in recs),
            "locations": sorted({v["location"] for v in recs.values() if "tracks" in v.get("tables", ["tracks"])}),
            "rows_written": int(summary.get("rows_written", 0)), "rows_rejected": int(summary.get("rows_rejected", 0)),
            "unknown_agent_type_rows": unknown, "notes": ingest_notes(c.data)}


def _resample(c: AssessCtx) -> dict:
    r = c.settings["resample"]
    fit = check_frame_rate(c.data, r["hz"], r["max_gap"], c.raw)
    res = _PIPELINE["resample"](c.stage_ctx())
    return {"frame_rate": fit, "rows_out": res["rows_out"]}


def _windows(c: AssessCtx) -> dict:
    w, hz = c.settings["windows"], c.settings["resample"]["hz"]
    check_length(c.data, w, hz, c.raw)
    rep = _PIPELINE["windows"](c.stage_ctx())
    longest = check_length(c.data, w, hz, c.raw, targets=rep["targets"])
    return {"samples": rep["n_samples"], "targets": rep["targets"], "agents_dropped": rep["agents_dropped"],
            "longest_track_frames": longest, "records_too_short": rep["records_too_short"]}


def _fit(c: AssessCtx) -> dict:
    new = windows_scale(c.data_layout.windows)
    return check_scale(new, reference_scale(c.trained.run), c.settings["resample"]["hz"], c.raw)


def _predictor(c: AssessCtx) -> dict:
    from satp.stages.cache import build_cache_for

    res = build_cache_for(c.trained.run, c.data, c.run, c.device, force=True, quiet=True)
    return {m: res[m]["metrics"].get("test", {}) for m in ("predictor", "cv")}


def _sa(c: AssessCtx) -> dict:
    from satp.stages.sa import diagnose_cache

    return {v: diagnose_cache(c.trained.run, v, c.run_layout.cache, c.run, c.device)["summary"].get("test", {})
            for v in c.trained.sa_variants}


def _joint(c: AssessCtx) -> dict:
    from satp.stages.cache import cache_predictor
    from satp.stages.sa import diagnose_cache
    from satp.engine.frozen import load_joint_adapter

    adapter, meta = load_joint_adapter(c.trained.run, c.device)
    res = cache_predictor(adapter, c.data_layout.windows, c.run_layout.joint_cache, c.run, "joint", "default",
                          meta={"joint_checkpoint_hash": meta["checkpoint_hash"], "lambda": meta["lambda"]}, quiet=True)
    diag = diagnose_cache(c.trained.run, c.trained.joint_variant, c.run_layout.joint_cache, c.run, c.device)
    return {"joint": res["metrics"].get("test", {}), c.trained.joint_variant: diag["summary"].get("test", {})}


def _floors(c: AssessCtx) -> dict:
    """The run's no-learning floors on the new cache (module docstring of :mod:`satp.stages.floors`).

    floor_speed / floor_accel / floor_path need no training. The fitted floors (floor_fitted,
    floor_gbt) use the gradient-boosted regressions the trained run's floors stage kept
    (RUN_DIR/floors.models.pkl) when their record matches the run; otherwise (an older run, another
    scikit-learn) they are fitted again, deterministically, on exactly the trained run's own training
    cache rows (the same models), never on the new data. The result says which: {"models": {method:
    "kept" | "fitted again"}}.
    """
    from satp.stages import floors as F
    from satp.contracts.cache_store import CacheStore
    from satp.contracts.outputs import write_diagnostics
    from satp.contracts.window_store import WindowStore

    store = CacheStore(c.run_layout.cache)
    methods = c.trained.floors["methods"]
    models, how = _fitted_floors(c, methods)
    est, _ = F.floor_estimates(methods, store, WindowStore(c.data_layout.windows), models)
    index = store.index.sort("row")
    meta = {"stage": "floors", "trained_floors_key": c.trained.floors["key"], "features": list(F.FEATURES)}
    out = {}
    for m in methods:
        e = est[m]
        path = write_diagnostics(c.run, m, "default", "predictor", "default", index, e, e.mean(1), e[:, -1], meta)
        out[m] = c.rel(path)
    return {**out, **({"models": how} if how else {})}


def _fitted_floors(c: AssessCtx, methods) -> tuple[dict, dict]:
    """({fitted floor: its per-step regressors}, {fitted floor: "kept" | "fitted again"}): the trained run's
    (:func:`satp.stages.floors.run_models`, its seed)."""
    from satp.stages import floors as F

    fitted = [m for m in methods if m in F.FITTED]
    if not fitted:
        return {}, {}
    if c.trained.data is None:
        raise FileNotFoundError(f"{c.trained.layout.run_json}: the run's data folder is missing; {fitted[0]} needs "
                                "its training windows")
    return F.run_models(c.trained.run, fitted, c.trained.floors["seed"])


def _baseline(name: str) -> Callable[[AssessCtx], dict]:
    def body(c: AssessCtx) -> dict:
        from satp.stages.baselines import diagnose
        from satp.engine.training import seed_everything

        seed_everything(c.settings["evaluate"]["seed"])  # MC dropout samples: same seed, same tables
        out = diagnose(c.trained.run, name, c.device, splits=("test",), data_dir=c.data, out_dir=c.run)
        return {k: c.rel(Path(v)) for k, v in out.items()}

    return body


def _evaluate(c: AssessCtx) -> dict:
    df = _PIPELINE["evaluate"](c.stage_ctx())
    t1 = df.filter((pl.col("paper_table") == "I") & (pl.col("agent_group") == "all"))
    sas: dict[str, dict] = {}
    for r in t1.sort("method", "variant", "dataset", "error_kind").iter_rows(named=True):
        sas.setdefault(f"{r['method']}/{r['variant']}", {})[r["error_kind"]] = r["sas"]
    return {"rows": df.height, "sas_table_I": sas}


def data_name(c: AssessCtx) -> str:
    """The data's name: ``name`` when given, else its locations (INTERACTION scenario, SinD city), else its
    records (a SinD record folder given alone has no city: its location is 'unknown'), else its folder name."""
    if c.name:
        return c.name
    ing = c.results.get("ingest", {})
    locs = [loc for loc in ing.get("locations") or [] if loc != "unknown"]
    if 0 < len(locs) <= 3:
        return ", ".join(locs)
    recs = ing.get("records") or []
    if not locs and 0 < len(recs) <= 3:
        return ("record " if len(recs) == 1 else "records ") + ", ".join(recs)
    return c.raw.resolve().name


def report_title(c: AssessCtx) -> str:
    return (f"{data_name(c)} ({DATASET_DISPLAY.get(c.dataset, c.dataset)}): "
            f"self-aware trajectory prediction assessed with run {c.trained.name}")


def _report(c: AssessCtx) -> dict:
    from satp.report import build_report

    title = report_title(c)
    return {"report": c.rel(build_report(c.run, c.report, title=title)), "title": title}


# -- the table ---------------------------------------------------------------------------
def _ckpts(*prefixes: str) -> Callable[[AssessCtx], dict]:
    return lambda c: {k: v for k, v in c.trained.checkpoints.items() if k.split("/")[0] in prefixes}


def _tables(kind: str, *names: str) -> Callable[[AssessCtx], list[Path]]:
    """RUN_DIR/<kind>/<name>__default.parquet of OUT/run, per name."""
    return lambda c: [c.run_layout.table(kind, n) for n in names]


def _sa_files(c: AssessCtx, joint: bool) -> list[Path]:
    return sorted(p for p in c.run_layout.diagnostics.glob("sa__*.parquet") if p.stem.endswith("-joint") == joint)


def _baseline_tables(b) -> Callable[[AssessCtx], list[Path]]:
    pred, diag = _tables("predictions", *([b.name] if b.predictions else [])), _tables("diagnostics", *b.diagnostics)
    return lambda c: [*pred(c), *diag(c)]


def _device(c: AssessCtx) -> dict:
    from satp.device import resolve

    return {"device": resolve(c.device).type}


def _cache_key(run_dir: Path) -> str:
    from satp.contracts.cache_store import CacheStore
    from satp.stages.sa import cache_hash

    return cache_hash(RunLayout(run_dir).cache) if CacheStore.exists(RunLayout(run_dir).cache) else "none"


_METHOD_STEPS = ("predictor", "sa", "floors", "joint", *BASELINES)

STEPS: list[Step] = [
    Step("ingest", (), _ingest, lambda c: [c.data_layout.tracks, c.data_layout.ingest_report],
         inputs=lambda c: {"raw": tree_hash(c.raw)}, params=lambda c: {"dataset": c.dataset},
         clear=lambda c: [c.data]),
    Step("resample", ("ingest",), _resample, lambda c: [c.data_layout.tracks_2hz],
         params=lambda c: c.settings["resample"]),
    Step("windows", ("resample",), _windows, lambda c: [c.data_layout.windows],
         params=lambda c: {**c.settings["windows"], "splits": c.splits()}),
    Step("fit", ("windows",), _fit, lambda c: [],
         inputs=lambda c: {"train_cache": _cache_key(c.trained.run)}, params=lambda c: {"factor": SCALE_FACTOR}),
    Step("predictor", ("fit",), _predictor,
         lambda c: [c.run_layout.cache, *_tables("predictions", "predictor", "cv")(c)],
         inputs=_ckpts("predictor"), params=_device),
    Step("sa", ("predictor",), _sa,
         lambda c: [c.run_layout.table("diagnostics", "sa", v) for v in c.trained.sa_variants],
         inputs=_ckpts("sa"), params=_device,
         enabled=lambda c: bool(c.trained.sa_variants), clear=lambda c: _sa_files(c, False)),
    Step("floors", ("predictor",), _floors, lambda c: _tables("diagnostics", *c.trained.floors["methods"])(c),
         inputs=lambda c: {"trained_floors": c.trained.floors["key"]},
         enabled=lambda c: c.trained.floors is not None,
         clear=lambda c: sorted(c.run_layout.diagnostics.glob("floor_*__default.parquet"))),
    Step("joint", ("fit",), _joint,
         lambda c: [c.run_layout.joint, *_tables("predictions", "joint")(c),
                    c.run_layout.table("diagnostics", "sa", c.trained.joint_variant)],
         inputs=_ckpts("joint"), params=_device,
         enabled=lambda c: c.trained.joint_variant is not None,
         clear=lambda c: [c.run_layout.joint, *_tables("predictions", "joint")(c), *_sa_files(c, True)]),
    *[Step(b, ("fit",), _baseline(b), _baseline_tables(REGISTRY[b]),
           inputs=_ckpts(b, *(("predictor",) if REGISTRY[b].uses_predictor else ())),
           params=lambda c: {**_device(c), "seed": c.settings["evaluate"]["seed"]},
           enabled=lambda c, b=b: b in c.trained.baselines)
      for b in BASELINES],
    Step("evaluate", _METHOD_STEPS, _evaluate, lambda c: [c.run_layout.metrics, c.run_layout.test_sets,
                                                          c.run_layout.metrics_manifest],
         params=lambda c: c.settings["evaluate"],
         enabled=lambda c: bool(c.trained.sa_variants or c.trained.joint_variant or c.trained.baselines
                                or c.trained.floors)),
    Step("report", ("evaluate", *_METHOD_STEPS), _report, lambda c: [OutLayout(c.out).report_index],
         params=lambda c: {"title": report_title(c)}, clear=lambda c: [c.report]),
]
STEP_NAMES = [s.name for s in STEPS]

__all__ = ["AssessCtx", "Step", "STEPS", "STEP_NAMES", "data_name", "report_title"]

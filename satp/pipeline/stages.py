"""The pipeline's stage table: what each stage of ``satp run`` runs, reads and writes.

:data:`STAGES` lists the stages in run order; each :class:`Stage` names the
stages it depends on, its body (a call of one library function with the keyword
arguments of its config table, imported when it runs), whether the config
enables it, the outputs it owns (cleared before it runs afresh; an
``incremental`` stage keeps them unless it is itself forced: its body reuses
what its own manifests show unchanged) and its raw inputs (hashed into its key). :func:`stage_key` is the caching key of a stage
(its parameters, the keys of the stages it depends on, raw input hashes, the
code version), shared by the runner (:mod:`satp.pipeline.runner`) and ``satp
status`` (:mod:`satp.pipeline.status`).

Importing this module imports no stage function (and no torch): ``satp
status`` and ``satp --help`` read the table without loading a model.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from satp.contracts.layout import DataLayout, OutFolders, OutLayout, RunLayout
from satp.contracts.methods import BASELINE_DIAGNOSTICS, DEFAULT_VARIANT, with_seed
from satp.contracts.paths import record_path
from satp.io import clear_outputs, make_manifest, tree_hash
from satp.pipeline.config import BASELINES, ConfigError


@dataclass
class Ctx(OutFolders):
    config_path: Path
    config: dict
    out: Path
    report_dir: Path
    device: str = "auto"
    seed: int = 0

    @property
    def raw(self) -> Path:
        return OutLayout(self.out).raw

    def section(self, name: str) -> dict:
        return dict(self.config.get(name, {}))


@dataclass
class Stage:
    name: str
    deps: tuple[str, ...]
    run: Callable[[Ctx], Any]
    enabled: Callable[[Ctx], bool]
    outputs: Callable[[Ctx], list[Path]] = field(default=lambda ctx: [])
    raw_inputs: Callable[[Ctx], dict[str, Path]] = field(default=lambda ctx: {})
    help: str = ""
    #: the stage's body recomputes only what changed in its outputs, by manifests of its own, and removes what is
    #: stale: a rerun for a changed key (or for a ``--force`` of a stage upstream) keeps its outputs for it; only
    #: ``--force`` of this stage clears them first (the ``predictors`` stage, satp.pipeline.predictors)
    incremental: bool = False


def _kw(ctx: Ctx, section: str, drop: tuple[str, ...] = ()) -> dict:
    return {k: v for k, v in ctx.section(section).items() if k not in drop and not isinstance(v, dict)}


# -- stage bodies ------------------------------------------------------------------------
def _synth(ctx: Ctx) -> None:
    from satp.data import synth

    cfg = ctx.section("synth")
    if "sind" in cfg:
        synth.synth_sind(ctx.raw / "sind", **cfg["sind"])
    if "interaction" in cfg:
        synth.synth_interaction(ctx.raw / "interaction", **cfg["interaction"])


def _ingest_sources(ctx: Ctx) -> dict[str, Path]:
    cfg = ctx.section("ingest")
    synth_cfg = ctx.section("synth")
    src: dict[str, Path] = {}
    for ds in ("sind", "interaction"):
        if cfg.get(ds):  # a relative path is taken from the working folder, else from the config's folder
            p = Path(cfg[ds]).expanduser()
            if not p.is_absolute() and not p.exists():
                p = (ctx.config_path.parent / p).resolve()
            src[ds] = p
        elif ds in synth_cfg:
            src[ds] = ctx.raw / ds
    return src


def _ingest(ctx: Ctx) -> None:
    from satp.data import ingest

    src = _ingest_sources(ctx)
    if not src:
        raise ConfigError(f"{ctx.config_path}: no data: give [ingest] sind/interaction paths or a [synth] table")
    for ds, path in src.items():
        if not path.exists():
            raise ConfigError(f"{ctx.config_path}: [ingest] {ds} = {path}: no such folder")
        getattr(ingest, f"ingest_{ds}")(path, ctx.data, **_engine(ctx))


def _engine(ctx: Ctx) -> dict:
    """``[run] backend / workers`` for the per-record data stages (satp.parallel; not part of any stage key:
    every backend writes the same bytes)."""
    run = ctx.section("run")
    return {k: run[k] for k in ("backend", "workers") if k in run}


def _resample(ctx: Ctx) -> dict:
    from satp.data.resample import resample

    return resample(ctx.data, **_kw(ctx, "resample"), **_engine(ctx))


def _windows(ctx: Ctx) -> dict:
    from satp.data.windows import build_windows

    kw = _kw(ctx, "windows")
    splits = ctx.section("windows").get("splits")
    return build_windows(ctx.data, splits=splits, **kw, **_engine(ctx))


def _predictor(ctx: Ctx) -> None:
    from satp.stages.predictor import train_predictor

    train_predictor(ctx.data, ctx.run, device=ctx.device, **{"seed": ctx.seed, **_kw(ctx, "predictor")})


def _cache(ctx: Ctx) -> None:
    from satp.stages.cache import build_cache

    build_cache(ctx.run, device=ctx.device)


def _sa(ctx: Ctx) -> None:
    from satp.stages import sa

    cfg = ctx.section("sa")
    common = {"seed": ctx.seed, **{k: v for k, v in cfg.items() if k not in ("variants", "seeds")}}
    variants = cfg.get("variants") or [{}]
    for v in variants:
        for seed in _seeds(cfg):  # [sa] seeds: each variant once per seed, named <variant>-seed<k>
            kw = {} if seed is None else {"seed": seed, "name_seed": True}
            if v.get("residual") and "floor_seed" not in v:  # a hybrid's floor_gbt: the floors stage's seed
                kw["floor_seed"] = ctx.seed
            sa.train_sa(ctx.run, device=ctx.device, **{**common, **v, **kw})


def _seeds(cfg: dict) -> list[int | None]:
    """A table's ``seeds`` list (one training per seed, seed-suffixed names), or [None]: once, unsuffixed."""
    return list(cfg["seeds"]) if cfg.get("seeds") else [None]


def _joint(ctx: Ctx) -> None:
    from satp.stages.joint import train_joint

    kw = {"seed": ctx.seed, **_kw(ctx, "joint", drop=("seeds",))}
    for seed in _seeds(ctx.section("joint")):  # [joint] seeds: one model per seed, RUN_DIR/joint-seed<k>
        train_joint(ctx.data, ctx.run, device=ctx.device, **{**kw, **({} if seed is None else
                                                                       {"seed": seed, "name_seed": True})})


def _joint_outputs(ctx: Ctx) -> list[Path]:
    """RUN_DIR/joint, every RUN_DIR/joint-seed<k> and their tables (a seed no longer configured goes too)."""
    lay = RunLayout(ctx.run)
    return [lay.joint, *lay.joint_seed_dirs(), *sorted(lay.predictions.glob("joint__*.parquet")),
            *sorted(lay.diagnostics.glob("sa__*-joint.parquet")), *sorted(lay.diagnostics.glob("sa__*-joint-seed*.parquet"))]


def _baseline(name: str) -> Callable[[Ctx], None]:
    def body(ctx: Ctx) -> None:
        from satp.stages import baselines

        cfg = ctx.section("baselines").get(name, {})
        kw = {"seed": ctx.seed, **{k: v for k, v in cfg.items() if k != "seeds"}}
        for seed in _seeds(cfg):  # seeds: one training per seed in its own folder, tables variant seed<k>
            extra = {} if seed is None else {"seed": seed, "name_seed": True}
            res = baselines.train_baseline(name, ctx.data, ctx.run, device=ctx.device, **{**kw, **extra})
            where = {} if seed is None else {"data_dir": ctx.data, "out_dir": ctx.run,
                                             "variant": with_seed(DEFAULT_VARIANT, seed)}
            for method in _BASELINE_METHODS[name]:  # evaluation reads the test split, calibration the calib split
                baselines.diagnose(res.get("run_dir", ctx.run), method, device=ctx.device, splits=["calib", "test"],
                                   **where)

    return body


#: baseline stage -> the diagnostics tables it writes (satp.contracts.methods; the registry's names)
_BASELINE_METHODS = BASELINE_DIAGNOSTICS
_BASELINES = BASELINES


def _evaluate_kw(ctx: Ctx) -> dict:
    """[evaluate]'s keyword arguments; ``test_sets`` may be a table ([evaluate.test_sets]: named sets)."""
    kw = _kw(ctx, "evaluate")
    if "test_sets" in ctx.section("evaluate"):
        kw["test_sets"] = ctx.section("evaluate")["test_sets"]
    return kw


def _evaluate(ctx: Ctx) -> Any:  # the metrics table (polars)
    from satp.eval.evaluate import evaluate

    return evaluate(ctx.run, **{"seed": ctx.seed, **_evaluate_kw(ctx)})


def _floors(ctx: Ctx) -> None:
    from satp.stages.floors import run_floors

    run_floors(ctx.run, **{"seed": ctx.seed, **_kw(ctx, "floors")})


def _calibrate(ctx: Ctx) -> None:
    from satp.eval.calibrate import calibrate

    calibrate(ctx.run, **{"seed": ctx.seed, **ctx.section("calibrate")})


def _replay(ctx: Ctx) -> None:
    """Stream one raw record (``[replay] record``, relative to DIR/raw) through the online API (satp.online)."""
    from satp.online.replay import replay

    sec = ctx.section("replay")
    record = sec.pop("record")
    replay(ctx.run, ctx.raw / record, out_dir=RunLayout(ctx.run).replay(Path(record).name), **sec)


def _bench(ctx: Ctx) -> None:
    from satp.eval.bench import bench_inference

    bench_inference(ctx.run, device=ctx.device, **_kw(ctx, "bench"))


def _report(ctx: Ctx) -> None:
    from satp.report import build_report

    build_report(ctx.run, ctx.report_dir, title=ctx.section("report").get("title"))


def _predictors(ctx: Ctx) -> None:
    """``[predictors.NAME]``: further predictors (a predictions file or ``module:Class``), each assessed like the
    built-in one into RUN_DIR/predictors/NAME (satp.pipeline.predictors)."""
    from satp import console
    from satp.pipeline.predictors import add_predictors

    add_predictors(ctx.run, ctx.section("predictors"), ctx.config_path.parent, ctx.device, ctx.seed,
                   _evaluate_kw(ctx), ctx.section("calibrate"), quiet=console.is_quiet())


def _predictor_files(ctx: Ctx) -> dict[str, Path]:
    from satp.pipeline.predictors import predictor_files

    return predictor_files(ctx.section("predictors"), ctx.config_path.parent)


def _has(section: str) -> Callable[[Ctx], bool]:
    return lambda ctx: section in ctx.config


def _baseline_enabled(name: str) -> Callable[[Ctx], bool]:
    return lambda ctx: name in ctx.section("baselines").get("methods", [])


STAGES: list[Stage] = [
    Stage("synth", (), _synth, _has("synth"), lambda c: [c.raw], help="write synthetic raw CSVs"),
    Stage("ingest", ("synth",), _ingest, lambda c: True,
          lambda c: [c.data / n for n in ("tracks", "vehicle_meta", "ped_meta", "traffic_lights",
                                          "recording_meta", "ingest_report.json")],
          raw_inputs=_ingest_sources, help="raw CSVs -> canonical Parquet"),
    Stage("resample", ("ingest",), _resample, lambda c: True, lambda c: [DataLayout(c.data).tracks_2hz],
          help="tracks -> 2 Hz grid"),
    Stage("windows", ("resample",), _windows, lambda c: True, lambda c: [DataLayout(c.data).windows],
          help="6 s windows and graph tensors"),
    Stage("predictor", ("windows",), _predictor, lambda c: True, lambda c: [RunLayout(c.run).predictor],
          help="train the GRIP++-style predictor"),
    Stage("cache", ("predictor",), _cache, lambda c: True,
          lambda c: [RunLayout(c.run).cache, RunLayout(c.run).table("predictions", "predictor")],
          help="cache predictions and graph features"),
    Stage("sa", ("cache",), _sa, _has("sa"), lambda c: [RunLayout(c.run).sa_root], help="train the self-awareness module"),
    Stage("floors", ("cache",), _floors, _has("floors"),
          lambda c: [RunLayout(c.run).floors_manifest, RunLayout(c.run).floors_models,
                     *[RunLayout(c.run).table("diagnostics", m)
                       for m in ("floor_speed", "floor_accel", "floor_path", "floor_fitted", "floor_gbt")]],
          help="no-learning floors: kinematic scores and a fitted regression"),
    Stage("joint", ("windows",), _joint, _has("joint"), _joint_outputs,
          help="single-stage predictor + module (Table IV)"),
    *[
        Stage(b, ("cache",), _baseline(b), _baseline_enabled(b), lambda c, b=b: [RunLayout(c.run).baselines / b],
              help=f"baseline {b}")
        for b in _BASELINES
    ],
    Stage("evaluate", ("cache", "sa", "floors", "joint", *_BASELINES), _evaluate, _has("evaluate"),
          lambda c: [RunLayout(c.run).metrics, RunLayout(c.run).test_sets],
          help="cutoff curves, AUCOC, SAS per test set"),
    Stage("calibrate", ("cache", "sa", "floors", "joint", *_BASELINES, "evaluate"), _calibrate,
          _has("calibrate"), lambda c: [c.run / f"{t}.parquet" for t in ("bounds", "coverage", "alarms", "slices")],
          help="conformal error bounds, failure alarms, scenario slices"),
    Stage("predictors", ("cache", "sa", "floors", "evaluate", "calibrate"), _predictors, _has("predictors"),
          lambda c: [RunLayout(c.run).predictors_root], raw_inputs=_predictor_files,
          help="further predictors (a predictions file or module:Class), assessed side by side", incremental=True),
    Stage("replay", ("calibrate",), _replay, _has("replay"), lambda c: [RunLayout(c.run).replay_root],
          help="stream one raw record through the online API: latency and an animation"),
    Stage("bench", ("cache", "sa", *_BASELINES), _bench, _has("bench"),
          lambda c: [RunLayout(c.run).efficiency], help="parameters and time per frame"),
    Stage("report", ("evaluate", "calibrate", "predictors", "replay", "bench"), _report, _has("report"), lambda c: [c.report_dir],
          help="self-contained HTML report"),
]
STAGE_NAMES = [s.name for s in STAGES]
_BY_NAME = {s.name: s for s in STAGES}

def stage_key(ctx: Ctx, stage: Stage, keys: dict[str, str]) -> dict:
    """The manifest (with its ``key``) the stage gets under ``ctx``; ``keys``: the keys of the stages before it."""
    params = {"config": ctx.section(stage.name), "seed": ctx.seed}
    if stage.name in _BASELINE_METHODS:
        params["config"] = ctx.section("baselines").get(stage.name, {})
    if stage.name == "ingest":
        params["sources"] = {k: record_path(v, OutLayout(ctx.out).manifests) for k, v in stage.raw_inputs(ctx).items()}
    inputs = {d: keys[d] for d in stage.deps if d in keys}
    for name, p in stage.raw_inputs(ctx).items():
        if stage.name == "ingest" and "synth" in keys and name in ctx.section("synth"):
            continue  # synthetic raw data is covered by the synth stage's key
        inputs[f"raw:{name}"] = tree_hash(p) if p.exists() else "missing"
    return make_manifest(stage.name, inputs, params)


def sections(stage: str) -> set[str]:
    """Config tables that feed ``stage`` (for recording which overrides it saw)."""
    return {"baselines" if stage in _BASELINE_METHODS else stage, "run"}


def downstream(name: str) -> set[str]:
    """The stages that depend on ``name``, directly or through others."""
    found: set[str] = set()
    changed = True
    while changed:
        changed = False
        for s in STAGES:
            if s.name not in found and (name in s.deps or found & set(s.deps)):
                found.add(s.name)
                changed = True
    return found


_stage_key = stage_key  # the names the runner's callers and tests knew


__all__ = ["Ctx", "Stage", "STAGES", "STAGE_NAMES", "stage_key", "downstream", "sections", "clear_outputs"]

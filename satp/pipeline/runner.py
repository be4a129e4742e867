"""One command end to end: TOML run configs, stage caching and resumable runs.

A config in ``pipeline/`` names which data, which stages and which parameters.
Each table of the config is the keyword arguments of one library function, so
the config is validated against those functions' signatures: an unknown key is
an error naming the file, the table and the allowed keys.

``run_pipeline`` runs the enabled stages in order::

    synth -> ingest -> resample -> windows -> predictor -> cache -> sa -> floors -> joint
          -> mu -> mc_dropout -> ensemble -> ae -> evaluate -> calibrate -> replay -> bench -> report

Everything lives under ``--out DIR``: ``DIR/raw`` (synthetic raw CSVs),
``DIR/data`` (DATA_DIR), ``DIR/run`` (RUN_DIR), ``DIR/report``,
``DIR/manifests/<stage>.json`` and ``DIR/run.log``.

Caching: a stage's key hashes its parameters, the keys of the stages it depends
on, the hashes of raw inputs (ingest) and the code version. A stage whose
manifest has the same key is skipped with a one-line message; a changed
parameter re-runs that stage and everything that depends on it, nothing else.
Before a stage runs, ``DIR/manifests/<stage>.started`` records its key; a run
killed mid-stage resumes that stage on the next call (training stages continue
from their last completed epoch) when the key is unchanged, and starts it
afresh (its outputs cleared) when it changed.
"""

from __future__ import annotations

import inspect
import logging
import shutil
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from satp import console
from satp.contracts.layout import DataLayout, OutFolders, OutLayout, RunLayout
from satp.contracts.methods import DEFAULT_VARIANT, with_seed
from satp.contracts.paths import record_path
from satp.io import code_version, make_manifest, read_json, tree_hash, write_json
from satp.locks import data_folder, folder_lock
from satp.parallel import shared_engine
from satp.stages.baselines import REGISTRY

#: The shipped configs (``pipeline/`` of the repository; a copy inside the installed package).
PIPELINE_DIR = Path(__file__).resolve().parent.parent / "_resources" / "pipeline"

log = logging.getLogger("satp.pipeline.runner")


class ConfigError(ValueError):
    """A pipeline config is invalid; the message names the file and key."""


# --------------------------------------------------------------------------------------
# Context and stage table
# --------------------------------------------------------------------------------------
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


def _resample(ctx: Ctx) -> None:
    from satp.data.resample import resample

    resample(ctx.data, **_kw(ctx, "resample"), **_engine(ctx))


def _windows(ctx: Ctx) -> None:
    from satp.data.windows import build_windows

    kw = _kw(ctx, "windows")
    splits = ctx.section("windows").get("splits")
    build_windows(ctx.data, splits=splits, **kw, **_engine(ctx))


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
            sa.train_sa(ctx.run, device=ctx.device, **{**common, **v, **kw})


def _seeds(cfg: dict) -> list[int | None]:
    """A table's ``seeds`` list (one training per seed, seed-suffixed names), or [None]: once, unsuffixed."""
    return list(cfg["seeds"]) if cfg.get("seeds") else [None]


def _joint(ctx: Ctx) -> None:
    from satp.stages.joint import train_joint

    train_joint(ctx.data, ctx.run, device=ctx.device, **{"seed": ctx.seed, **_kw(ctx, "joint")})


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


#: baseline stage -> the diagnostics tables it writes (satp.stages.baselines.REGISTRY is the one list)
_BASELINE_METHODS = {name: b.diagnostics for name, b in REGISTRY.items()}
_BASELINES = tuple(REGISTRY)


def _evaluate(ctx: Ctx) -> None:
    from satp.eval.evaluate import evaluate

    evaluate(ctx.run, **{"seed": ctx.seed, **_kw(ctx, "evaluate")})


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

    build_report(ctx.run, ctx.report_dir)


def _predictors(ctx: Ctx) -> None:
    """``[predictors.NAME]``: further predictors (a predictions file or ``module:Class``), each assessed like the
    built-in one into RUN_DIR/predictors/NAME (satp.pipeline.predictors)."""
    from satp.pipeline.predictors import add_predictors

    add_predictors(ctx.run, ctx.section("predictors"), ctx.config_path.parent, ctx.device, ctx.seed,
                   _kw(ctx, "evaluate"), ctx.section("calibrate"), quiet=console.is_quiet())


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
          lambda c: [RunLayout(c.run).cache, RunLayout(c.run).predictions / "predictor__default.parquet"],
          help="cache predictions and graph features"),
    Stage("sa", ("cache",), _sa, _has("sa"), lambda c: [RunLayout(c.run).sa_root], help="train the self-awareness module"),
    Stage("floors", ("cache",), _floors, _has("floors"),
          lambda c: [RunLayout(c.run).floors_manifest, *[RunLayout(c.run).diagnostics / f"{m}__default.parquet"
                                                         for m in ("floor_speed", "floor_accel", "floor_path",
                                                                   "floor_fitted", "floor_gbt")]],
          help="no-learning floors: kinematic scores and a fitted regression"),
    Stage("joint", ("windows",), _joint, _has("joint"), lambda c: [RunLayout(c.run).joint],
          help="single-stage predictor + module (Table IV)"),
    *[
        Stage(b, ("cache",), _baseline(b), _baseline_enabled(b), lambda c, b=b: [RunLayout(c.run).baselines / b],
              help=f"baseline {b}")
        for b in _BASELINES
    ],
    Stage("evaluate", ("cache", "sa", "floors", "joint", *_BASELINES), _evaluate, _has("evaluate"),
          lambda c: [RunLayout(c.run).metrics], help="cutoff curves, AUCOC, SAS"),
    Stage("calibrate", ("cache", "sa", "floors", "joint", *_BASELINES, "evaluate"), _calibrate,
          _has("calibrate"), lambda c: [c.run / f"{t}.parquet" for t in ("bounds", "coverage", "alarms", "slices")],
          help="conformal error bounds, failure alarms, scenario slices"),
    Stage("predictors", ("cache", "sa", "floors", "evaluate", "calibrate"), _predictors, _has("predictors"),
          lambda c: [RunLayout(c.run).predictors_root], raw_inputs=_predictor_files,
          help="further predictors (a predictions file or module:Class), assessed side by side"),
    Stage("replay", ("calibrate",), _replay, _has("replay"), lambda c: [RunLayout(c.run).replay_root],
          help="stream one raw record through the online API: latency and an animation"),
    Stage("bench", ("cache", "sa", *_BASELINES), _bench, _has("bench"),
          lambda c: [RunLayout(c.run).efficiency], help="parameters and time per frame"),
    Stage("report", ("evaluate", "calibrate", "predictors", "replay", "bench"), _report, _has("report"), lambda c: [c.report_dir],
          help="self-contained HTML report"),
]
STAGE_NAMES = [s.name for s in STAGES]
_BY_NAME = {s.name: s for s in STAGES}


# --------------------------------------------------------------------------------------
# Config loading and validation
# --------------------------------------------------------------------------------------
def _allowed(fn: Callable, skip: int) -> set[str] | None:
    """Keyword names ``fn`` accepts after its first ``skip`` positional args (None = any)."""
    sig = inspect.signature(fn)
    params = list(sig.parameters.values())[skip:]
    if any(p.kind == p.VAR_KEYWORD for p in params):
        return None
    return {p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}


def _targets() -> dict[str, tuple[str, str, int]]:
    """Config table -> (module, function, positional args the pipeline supplies)."""
    return {
        "synth.sind": ("satp.data.synth", "synth_sind", 1),
        "synth.interaction": ("satp.data.synth", "synth_interaction", 1),
        "resample": ("satp.data.resample", "resample", 1),
        "windows": ("satp.data.windows", "build_windows", 1),
        "predictor": ("satp.stages.predictor", "train_predictor", 2),
        "sa": ("satp.stages.sa", "train_sa", 1),
        "sa.variants": ("satp.stages.sa", "train_sa", 1),
        "joint": ("satp.stages.joint", "train_joint", 2),
        **{f"baselines.{b}": ("satp.stages.baselines", "train_baseline", 3) for b in _BASELINES},
        "floors": ("satp.stages.floors", "run_floors", 1),
        "evaluate": ("satp.eval.evaluate", "evaluate", 1),
        "calibrate": ("satp.eval.calibrate", "calibrate", 1),
        "bench": ("satp.eval.bench", "bench_inference", 1),
        "replay": ("satp.online.replay", "replay", 2),
    }


_TOP = {
    "run": {"name", "seed", "device", "description", "backend", "workers"},
    "synth": {"sind", "interaction"},
    "ingest": {"sind", "interaction"},
    "baselines": {"methods", *_BASELINES},
    "report": {"title"},
    "predictors": None,  # [predictors.NAME] tables: satp.pipeline.predictors.check_predictors
}
_EXTRA = {"windows": {"splits"}, "sa": {"variants", "seeds"}, "replay": {"record"},
          **{f"baselines.{b}": {"seeds"} for b in _BASELINES}}


def _check_keys(path: Path, where: str, got: dict, allowed: set[str] | None) -> None:
    if allowed is None:
        return
    unknown = sorted(set(got) - allowed)
    if unknown:
        raise ConfigError(f"{path}: [{where}] unknown key(s) {unknown}; allowed: {sorted(allowed)}")


def validate_config(path: Path, cfg: dict, origin: dict[str, dict[str, str]] | None = None) -> None:
    """Raise :class:`ConfigError` for unknown tables or keys (checked against the stage functions) and for
    values of the wrong type or out of range (:mod:`satp.pipeline.config`: each value against its function's
    annotation and ``RANGES``). ``origin``: table -> key -> the ``--set`` item that gave the value."""
    import importlib

    from satp.pipeline.config import TOP_TYPES, check_table

    origin = origin or {}

    known_tables = set(_TOP) | {"resample", "windows", "predictor", "cache", "sa", "floors", "joint", "evaluate", "calibrate",
                                   "bench", "replay"}
    _check_keys(path, "<top level>", cfg, known_tables)
    for table, keys in _TOP.items():
        if table in cfg:
            if not isinstance(cfg[table], dict):
                raise ConfigError(f"{path}: [{table}] must be a table")
            _check_keys(path, table, cfg[table], keys)
            check_table(path, table, {k: v for k, v in cfg[table].items() if k in TOP_TYPES.get(table, {})},
                        types_=TOP_TYPES.get(table), origin=origin.get(table))
    if "predictors" in cfg:
        from satp.pipeline.predictors import check_predictors

        try:
            check_predictors(str(path), cfg["predictors"])
        except ValueError as e:
            raise ConfigError(str(e)) from None
    bl = cfg.get("baselines", {}).get("methods", [])
    bad = sorted(set(bl) - set(_BASELINE_METHODS))
    if bad:
        raise ConfigError(f"{path}: [baselines] methods: unknown {bad}; allowed: {sorted(_BASELINE_METHODS)}")
    for dotted, (mod, fn, skip) in _targets().items():
        parts = dotted.split(".")
        node: Any = cfg
        for p in parts:
            node = node.get(p) if isinstance(node, dict) else None
            if node is None:
                break
        if node is None:
            continue
        try:
            target = getattr(importlib.import_module(mod), fn)
            allowed = _allowed(target, skip)
        except (ImportError, AttributeError) as e:
            raise ConfigError(f"{path}: [{dotted}] needs {mod}.{fn}, which is not available: {e}") from e
        if allowed is not None:
            allowed = allowed - {"device"} | _EXTRA.get(dotted, set())
        items = node if isinstance(node, list) else [node]
        for i, item in enumerate(items):
            if not isinstance(item, dict):
                raise ConfigError(f"{path}: [{dotted}] must be a table")
            sub = {k: v for k, v in item.items() if not (isinstance(v, dict) and k not in _EXTRA.get(dotted, ()))}
            if dotted == "sa":
                sub.pop("variants", None)
            _check_keys(path, dotted, sub, allowed)
            check_table(path, f"{dotted}[{i}]" if isinstance(node, list) else dotted,
                        {k: v for k, v in item.items() if not (dotted == "sa" and k == "variants")}, fn=target,
                        origin=origin.get(dotted))


def parse_override(item: str) -> tuple[list[str], Any]:
    """``"table.key=value"`` -> (["table", "key"], value).

    The value is read as a TOML value (``50``, ``0.5``, ``true``, ``"text"``,
    ``[1, 2]``, ``{ a = 1 }``); anything that is not valid TOML is taken as a
    plain string, so a path needs no quotes (``ingest.sind=/data/SinD``).
    """
    key, sep, raw = item.partition("=")
    parts = [p.strip() for p in key.split(".")]
    if not sep or not all(parts):
        raise ConfigError(f"--set {item!r}: expected TABLE.KEY=VALUE, e.g. predictor.epochs=50")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return parts, value


def apply_overrides(cfg: dict, overrides: list[str] | tuple[str, ...]) -> dict:
    """A copy of ``cfg`` with every ``--set TABLE.KEY=VALUE`` applied (validated afterwards like the file)."""
    import copy

    out = copy.deepcopy(cfg)
    for item in overrides:
        parts, value = parse_override(item)
        node = out
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {item!r}: [{p}] is not a table")
            node = nxt
        node[parts[-1]] = value
    return out


def find_config(path: str | Path) -> Path:
    """The config file ``path`` names: the path itself, else ``pipeline/<path>`` or ``pipeline/<path>.toml``."""
    path = Path(path)
    if not path.exists() and (PIPELINE_DIR / path).exists():
        path = PIPELINE_DIR / path
    if not path.exists() and (PIPELINE_DIR / f"{path}.toml").exists():
        path = PIPELINE_DIR / f"{path}.toml"
    if not path.exists():
        raise ConfigError(f"{path}: no such pipeline config")
    return path


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> dict:
    """Read and validate a pipeline TOML file (plus ``--set`` overrides); a bare name is looked up in ``pipeline/``."""
    path = find_config(path)
    try:
        cfg = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML: {e}") from e
    origin: dict[str, dict[str, str]] = {}
    if overrides:
        cfg = apply_overrides(cfg, overrides)
        for item in overrides:
            parts, _ = parse_override(item)
            origin.setdefault(".".join(parts[:-1]), {})[parts[-1]] = item
    validate_config(path, cfg, origin)
    return cfg


# --------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------
def _setup_logging(out: Path, quiet: bool, verbose: bool) -> list[tuple[logging.Logger, logging.Handler]]:
    """Stage messages and Python warnings to ``out/run.log``; to stderr too unless ``quiet`` (errors always)."""
    out.mkdir(parents=True, exist_ok=True)
    fh = _LogFile(OutLayout(out).log)
    fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    fh.setLevel(logging.DEBUG)
    sh = logging.StreamHandler(sys.stderr)
    sh.setFormatter(logging.Formatter("%(message)s"))
    sh.setLevel(logging.ERROR if quiet else logging.DEBUG if verbose else logging.INFO)
    logging.captureWarnings(True)
    added = []
    for lg in (log, logging.getLogger("py.warnings")):
        lg.setLevel(logging.DEBUG)
        lg.propagate = False
        for h in (fh, sh):
            lg.addHandler(h)
            added.append((lg, h))
    return added


class _LogFile(logging.FileHandler):
    """run.log; a write that fails (a full disk) is dropped instead of printing a traceback per line."""

    def handleError(self, record: logging.LogRecord) -> None:  # noqa: N802 (logging's name)
        pass


def _stage_key(ctx: Ctx, stage: Stage, keys: dict[str, str]) -> dict:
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


def _clear(paths: list[Path]) -> None:
    for p in paths:
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def run_pipeline(
    config: str | Path,
    out: str | Path,
    from_stage: str | None = None,
    until: str | None = None,
    force: tuple[str, ...] | list[str] = (),
    quiet: bool = False,
    verbose: bool = False,
    report_dir: str | Path | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    wait: bool | float = False,
) -> dict:
    """Run a pipeline config's stages under ``out`` (see :func:`_run_pipeline` for the arguments).

    The config (with ``overrides``) is validated first, every value against
    its function's annotation and range (nothing runs on an error). Then the
    run holds the locks of ``out`` and ``out/data`` (:mod:`satp.locks`) to the
    end: another process writing either makes this raise
    :class:`satp.locks.FolderBusy` ("DIR is being written by pid N (since
    ...)") unless ``wait`` (True, or seconds) lets it wait.
    """
    for s in [from_stage, until, *force]:
        if s is not None and s not in STAGE_NAMES:
            raise ConfigError(f"unknown stage '{s}'; stages: {', '.join(STAGE_NAMES)}")
    cfg = load_config(Path(config), overrides)
    with folder_lock(Path(out), wait=wait), data_folder(Path(out) / "data", wait=wait), shared_engine():
        return _run_pipeline(config, cfg, out, from_stage, until, force, quiet, verbose, report_dir, overrides)


def _run_pipeline(
    config: str | Path,
    cfg: dict,
    out: str | Path,
    from_stage: str | None = None,
    until: str | None = None,
    force: tuple[str, ...] | list[str] = (),
    quiet: bool = False,
    verbose: bool = False,
    report_dir: str | Path | None = None,
    overrides: list[str] | tuple[str, ...] = (),
) -> dict:
    """Run a pipeline config's stages under ``out`` (holding its locks: :func:`run_pipeline`).

    ``overrides``: ``TABLE.KEY=VALUE`` strings applied on top of the file
    (:func:`apply_overrides`); they change the stage keys like an edit of the
    file would, and are written to ``run.log`` and to each stage's manifest.
    ``quiet``: nothing on the terminal but errors (progress bars, epoch lines
    and warnings go to ``run.log`` only).

    Returns {"status": {stage: 'ran'|'skipped'|'disabled'|'out of range'|'failed'},
    "timings", "out", "report"}. A failing stage is logged (``run.log`` names it
    and its error, ``manifests/<stage>.failed`` records it) and its exception
    is re-raised. ``cfg``: the config as :func:`load_config` read and validated it.
    """
    cfg_path = Path(config)
    out = Path(out)
    run_cfg = cfg.get("run", {})
    ctx = Ctx(config_path=cfg_path, config=cfg, out=out,
              report_dir=Path(report_dir) if report_dir else OutLayout(out).report,
              device=run_cfg.get("device", "auto"), seed=int(run_cfg.get("seed", 0)))
    handlers = _setup_logging(out, quiet, verbose)
    man_dir = OutLayout(out).manifests
    man_dir.mkdir(parents=True, exist_ok=True)
    lo = STAGE_NAMES.index(from_stage) if from_stage else 0
    hi = STAGE_NAMES.index(until) if until else len(STAGE_NAMES) - 1
    forced: set[str] = set()
    for f in force:  # a forced stage re-runs with everything downstream of it
        forced |= {f} | _downstream(f)
    status: dict[str, str] = {}
    timings: dict[str, float] = {}
    keys: dict[str, str] = {}
    t_all = time.perf_counter()
    log.info(f"satp {code_version()} pipeline {cfg_path} -> {out}")
    for item in overrides:
        log.info(f"override: --set {item}")
    failed: tuple[str, BaseException] | None = None
    run_rec = {"config": record_path(find_config(cfg_path).resolve(), man_dir), "overrides": list(overrides)}
    current = STAGE_NAMES[0]
    try:
        for i, stage in enumerate(STAGES):
            current = stage.name
            if not stage.enabled(ctx):
                status[stage.name] = "disabled"
                continue
            manifest = _stage_key(ctx, stage, keys)
            keys[stage.name] = manifest["key"]
            manifest["run"] = run_rec  # which config made it: `satp status` recomputes the keys from it
            done_path = man_dir / f"{stage.name}.json"
            if not (lo <= i <= hi):
                status[stage.name] = "out of range"
                continue
            done = done_path.exists() and read_json(done_path).get("key") == manifest["key"]
            if done and stage.name not in forced:
                status[stage.name] = "skipped"
                (man_dir / f"{stage.name}.failed").unlink(missing_ok=True)  # e.g. an input unreadable last time
                log.info(f"[{stage.name}] up to date, skipped")
                continue
            started = man_dir / f"{stage.name}.started"
            resumable = (started.exists() and read_json(started).get("key") == manifest["key"]
                         and stage.name not in forced)
            if not resumable:
                _clear(stage.outputs(ctx))
            done_path.unlink(missing_ok=True)
            write_json(started, manifest)
            log.info(f"[{stage.name}] {'resuming' if resumable else 'running'}: {stage.help}")
            t0 = time.perf_counter()
            (man_dir / f"{stage.name}.failed").unlink(missing_ok=True)
            try:
                with console.quiet(quiet):
                    stage.run(ctx)
            except BaseException as e:
                failed = (stage.name, e)
                status[stage.name] = "failed"
                log.error(f"[{stage.name}] FAILED after {time.perf_counter() - t0:.1f} s: {type(e).__name__}: {e}")
                try:  # on a full disk this may fail too: the stage's own error is the one to report
                    write_json(man_dir / f"{stage.name}.failed", {**manifest, "error": f"{type(e).__name__}: {e}"})
                except OSError as e2:
                    log.error(f"[{stage.name}] could not record the failure in {man_dir}: {e2}")
                raise
            timings[stage.name] = time.perf_counter() - t0
            manifest["seconds"] = round(timings[stage.name], 3)
            manifest["overrides"] = [o for o in overrides if o.split(".")[0].strip() in _sections(stage.name)]
            write_json(done_path, manifest)
            started.unlink(missing_ok=True)
            status[stage.name] = "ran"
            log.info(f"[{stage.name}] done in {timings[stage.name]:.1f} s")
    except BaseException as e:
        if failed is None:  # outside a stage body: e.g. hashing the stage's raw inputs (an unreadable file)
            failed = (current, e)
            status[current] = "failed"
            log.error(f"[{current}] FAILED before it started: {type(e).__name__}: {e}")
            try:
                write_json(man_dir / f"{current}.failed", {"stage": current, "run": run_rec,
                                                            "error": f"{type(e).__name__}: {e}"})
            except OSError as e2:
                log.error(f"[{current}] could not record the failure in {man_dir}: {e2}")
        raise
    finally:
        summary = ", ".join(f"{k}={v}" for k, v in status.items())
        if failed:
            log.error(f"pipeline FAILED at stage {failed[0]} after {time.perf_counter() - t_all:.1f} s: {summary}")
        else:
            log.info(f"pipeline finished in {time.perf_counter() - t_all:.1f} s: {summary}")
        logging.captureWarnings(False)
        for lg, h in handlers:
            lg.removeHandler(h)
            h.close()
    return {"status": status, "timings": timings, "out": str(out), "report": str(ctx.report_dir / "index.html")}


def _sections(stage: str) -> set[str]:
    """Config tables that feed ``stage`` (for recording which overrides it saw)."""
    return {"baselines" if stage in _BASELINE_METHODS else stage, "run"}


def _downstream(name: str) -> set[str]:
    found: set[str] = set()
    changed = True
    while changed:
        changed = False
        for s in STAGES:
            if s.name not in found and (name in s.deps or found & set(s.deps)):
                found.add(s.name)
                changed = True
    return found


def status(out: str | Path, config: str | Path | None = None, overrides: list[str] | None = None) -> dict:
    """Every stage of the out folder ``out`` as done / stale / failed / running / interrupted / disabled /
    not run, and the methods and variants its run holds: :func:`satp.pipeline.status.status`."""
    from satp.pipeline.status import status as _status

    return _status(out, config, overrides)

"""Several predictors in one run: assess an imported predictor, compare every predictor side by side.

A run's built-in predictor (GRIP++, ``RUN_DIR/cache``, method ``predictor``)
and constant velocity (method ``cv``) sit beside any number of further
predictors ``RUN_DIR/predictors/<NAME>/`` (:mod:`satp.stages.imported`: a
file of predictions or a ``module:Class``). :func:`assess_predictor` runs on
one of them what runs on the built-in one: the no-learning floors, every
self-awareness variant of the run that needs no GRIP++ graph feature (the
paper's fusion on the prediction, the agent-frame and kinematics variants,
the user's features in the feature path when the file has them), evaluate,
calibrate and the report, titled with NAME. The side-by-side comparison of
every predictor of a run is :func:`satp.eval.predictors.predictor_summary`.

A rerun of the pipeline's ``predictors`` stage (:func:`add_predictors`)
recomputes only what changed: a predictor whose source (the file's hash, or
``module:Class`` with its kwargs and the hash of the module's file), the
windows and the code are unchanged (``RUN_DIR/predictors/NAME/``
:data:`SOURCE_MANIFEST`) keeps its predictions; its floors, SA variants,
evaluate and calibrate are then skipped by their own manifests (which hash
their inputs) when those are unchanged, and the report is rebuilt. What none of
them owns is removed first, and so are a predictor no longer configured and an
SA variant the run no longer trains. Any other predictor is imported afresh
(its folder replaced). ``satp run --force predictors`` clears
``RUN_DIR/predictors`` and recomputes everything (:mod:`satp.pipeline.runner`).
"""

from __future__ import annotations

import importlib
import shutil
from pathlib import Path

from satp.console import say
from satp.contracts.layout import RunLayout
from satp.io import clear_outputs, file_hash, make_manifest, manifest_matches, read_json, write_json

#: SA variants an imported predictor gets when the run has trained none: the paper's fusion on the
#: prediction, and the agent-frame + kinematics variant (history and prediction in the heading frame).
DEFAULT_SA_VARIANTS = ({}, {"frame": "agent", "kinematics": True})
_TRAIN_KEYS = ("epochs", "batch_size", "lr", "step_size", "gamma", "seed", "patience")
_SIZE_KEYS = ("gf_hidden", "gf_layers", "hidden", "layers", "conv_kernel", "dropout")


def run_sa_variants(run_dir: str | Path) -> list[dict]:
    """The two-stage SA variants RUN_DIR has trained, as ``train_sa`` keyword arguments (fusion, estimator,
    label, frame, kinematics, source, select, training budget, module sizes), sorted by variant name."""
    from satp.models.sa import SAConfig

    out = []
    for cfg_path in sorted(RunLayout(run_dir).sa_root.glob("*/config.json")):
        cfg = read_json(cfg_path)
        sa = cfg.get("sa_config", {})
        kw = {k: sa[k] for k in ("fusion", "estimator", "label", "frame", "kinematics", "graph", "residual")
              if k in sa}
        kw.update(source=cfg.get("source", "train"), select=cfg.get("select", "sas"))
        man = cfg_path.parent / "manifest.json"
        train = read_json(man).get("params", {}).get("train", {}) if man.exists() else {}
        kw.update({k: train[k] for k in _TRAIN_KEYS if train.get(k) is not None})
        sizes = {k: sa[k] for k in _SIZE_KEYS if k in sa}
        if sizes:
            kw["config"] = SAConfig(**sizes)
        out.append(kw)
    return out


def needs_graph_feature(kw: dict) -> bool:
    """True for an SA variant whose only input is the predictor's feature (fusion ``gf``)."""
    return kw.get("fusion", "concat") == "gf"


def assess_predictor(run_dir: str | Path, name: str, sa_variants: list[dict] | None = None,
                     floors: bool = True, evaluate_kw: dict | None = None, calibrate_kw: dict | None = None,
                     report_dir: str | Path | None = None, device: str = "auto", seed: int = 0,
                     quiet: bool = False) -> dict:
    """Floors, SA variants, evaluate, calibrate and report on RUN_DIR/predictors/NAME (module docstring).

    Args:
        sa_variants: ``train_sa`` keyword arguments per variant; None = the variants RUN_DIR trained
            (:func:`run_sa_variants`), or :data:`DEFAULT_SA_VARIANTS` when it trained none.
        report_dir: where the report goes (default RUN_DIR/predictors/NAME/report); False-like "" = none.

    Returns {"folder", "notes" (one line per skipped variant), "sa" (variant names), "report" (path or None)}.
    """
    from satp.eval.calibrate import calibrate
    from satp.eval.evaluate import evaluate
    from satp.report import build_report
    from satp.stages import sa as sa_stage
    from satp.stages.floors import run_floors

    run_dir = Path(run_dir)
    sub = RunLayout(run_dir).imported(name)
    src_path = RunLayout(sub).predictor_source
    if not src_path.exists():
        raise FileNotFoundError(f"{src_path}: missing; run `satp import-predictions {run_dir} FILE --name {name}` first")
    source = read_json(src_path)
    has_features = bool(source.get("features"))
    variants = run_sa_variants(run_dir) if sa_variants is None else list(sa_variants)
    if not variants:
        variants = [dict(v) for v in DEFAULT_SA_VARIANTS]
    notes, trained = [], []
    if floors:
        run_floors(sub, seed=seed)
    for kw in variants:
        kw = {"seed": seed, **kw}
        if needs_graph_feature(kw) and not has_features:
            from satp.contracts.methods import variant_name

            v = variant_name(**{k: kw[k] for k in ("fusion", "estimator", "label", "source", "frame", "kinematics")
                                if k in kw})
            notes.append(f"[{name}] SA variant {v} skipped: it reads only the predictor's graph feature, and "
                         f"{source.get('file') or source.get('class')} has no feature columns")
            continue
        res = sa_stage.train_sa(sub, device=device, quiet=quiet, **kw)
        trained.append(res["variant"])
    for n in notes:
        say(n)
    if sa_variants is None:  # the sub-run mirrors the run's variants: one the run no longer trains is stale
        _drop_other_sa_variants(sub, trained)
    evaluate(sub, **{"seed": seed, **(evaluate_kw or {})})
    calibrate(sub, **{"seed": seed, **(calibrate_kw or {})})
    report = None
    if report_dir is None or report_dir:
        report = build_report(sub, Path(report_dir) if report_dir else sub / "report")
    return {"folder": str(sub), "notes": notes, "sa": trained, "report": str(report) if report else None}


def _drop_other_sa_variants(sub: Path, keep: list[str]) -> None:
    """Remove SUB's SA variants (sa/<variant>/ and diagnostics/sa__<variant>.parquet) not named in ``keep``;
    the dot-folders of sa/ (staging of a training, the shared floor_gbt estimates) have their own manifests."""
    lay = RunLayout(sub)
    if lay.sa_root.is_dir():
        for d in lay.sa_root.iterdir():
            if d.is_dir() and not d.name.startswith(".") and d.name not in keep:
                shutil.rmtree(d)
    tables = {lay.table("diagnostics", "sa", v).name for v in keep}
    for f in lay.diagnostics.glob("sa__*.parquet") if lay.diagnostics.is_dir() else ():
        if f.name not in tables:
            f.unlink()


#: Keys of one ``[predictors.NAME]`` table of a run config.
PREDICTOR_KEYS = {"source", "path", "kwargs"}


def check_predictors(where: str, table: dict) -> None:
    """Raise ValueError for a bad ``[predictors]`` table: each ``[predictors.NAME]`` has ``source = "file"`` with
    ``path = "..."`` (a predictions file), or ``source = "module:Class"`` with optional ``kwargs = {...}``."""
    from satp.stages.imported import check_name

    if not isinstance(table, dict):
        raise ValueError(f"{where}: [predictors] must be a table of [predictors.NAME] tables")
    for name, t in table.items():
        at = f"{where}: [predictors.{name}]"
        if not isinstance(t, dict):
            raise ValueError(f"{at} must be a table (source = \"file\", path = \"...\")")
        try:
            check_name(name)
        except ValueError as e:
            raise ValueError(f"{at}: {e}") from None
        unknown = sorted(set(t) - PREDICTOR_KEYS)
        if unknown:
            raise ValueError(f"{at}: unknown key(s) {unknown}; allowed: {sorted(PREDICTOR_KEYS)}")
        src = t.get("source")
        if src == "file":
            if not isinstance(t.get("path"), str) or "kwargs" in t:
                raise ValueError(f"{at}: source = \"file\" needs path = \"predictions.parquet\" (and no kwargs)")
        elif isinstance(src, str) and ":" in src:
            if "path" in t or not isinstance(t.get("kwargs", {}), dict):
                raise ValueError(f"{at}: source = \"{src}\" takes kwargs = {{...}} (a table), not path")
        else:
            raise ValueError(f"{at}: source = {src!r}; allowed: \"file\" (with path) or \"module:Class\"")


def predictor_files(table: dict, config_dir: Path) -> dict[str, Path]:
    """{NAME: predictions file} of the ``source = "file"`` predictors (a relative path is taken from the working
    folder when it exists there, else from the config's folder)."""
    out = {}
    for name, t in table.items():
        if isinstance(t, dict) and t.get("source") == "file" and isinstance(t.get("path"), str):
            p = Path(t["path"]).expanduser()
            out[name] = p if p.is_absolute() or p.exists() else (config_dir / p).resolve()
    return out


#: RUN_DIR/predictors/NAME/source.manifest.json: what NAME's predictions were made from (:func:`source_manifest`);
#: written after the import, so a folder without it (a kill in between, a ``satp import-predictions``) is imported again
SOURCE_MANIFEST = "source.manifest.json"


def _module_hash(spec: str) -> str:
    """The hash of the file of ``module:Class``'s module ("unloadable": the import fails, and the import step says
    why; "no file": a module without one). satp's own modules are in the code version as well."""
    mod = spec.partition(":")[0]
    try:
        f = getattr(importlib.import_module(mod), "__file__", None) if mod else None
    except Exception:  # noqa: BLE001 (cache_python_predictor reports it, one line)
        return "unloadable"
    return file_hash(f) if f else "no file"


def source_manifest(run_dir: str | Path, entry: dict, file: Path | None = None) -> dict:
    """The manifest of one ``[predictors.NAME]`` table's predictions in RUN_DIR: the source (``file`` with the
    file's hash, or ``module:Class`` with its kwargs and its module file's hash), the windows' hash and the code
    version (:func:`satp.io.make_manifest`). ``file``: the predictions file (:func:`predictor_files`)."""
    from satp.contracts.layout import DataLayout
    from satp.contracts.paths import run_data_dir
    from satp.engine.batches import data_hash

    inputs = {"windows": data_hash(DataLayout(run_data_dir(run_dir)).windows)}
    if entry["source"] == "file":
        inputs["file"] = file_hash(file) if file is not None and Path(file).is_file() else "missing"
        params = {"source": "file"}
    else:
        inputs["module"] = _module_hash(entry["source"])
        params = {"source": entry["source"], "kwargs": entry.get("kwargs") or {}}
    return make_manifest("predictors.source", inputs, params)


def _kept(sub: Path) -> set[str]:
    """What a rerun keeps of a predictor's folder whose predictions are unchanged: the import (run.json, cache,
    predictions, source and its manifest), and what each later step skips by a manifest of its own that hashes its
    inputs: the floors (their manifest and tables), the SA variants (sa/ and their diagnostics), evaluate (metrics,
    test sets) and calibrate (its four tables); each step recomputes what its manifest shows changed."""
    from satp.eval import calibrate, evaluate

    lay = RunLayout(sub)
    return {"run.json", "cache", "predictions", "diagnostics", "sa", lay.predictor_source.name, SOURCE_MANIFEST,
            lay.floors_manifest.name, lay.metrics.name, lay.test_sets.name, evaluate.MANIFEST_NAME,
            calibrate.MANIFEST_NAME, *(f"{t}.parquet" for t in calibrate.TABLES)}


def _keep_reusable(sub: Path) -> None:
    """Remove from SUB everything but :func:`_kept` (the report, anything else): in predictions/ all but the
    predictor's own table, in diagnostics/ all but the floors' and SA variants' tables. Dot-entries (a commit's
    journal and staging, settled by the step that owns them; the folder's lock) are left alone."""
    from satp.stages.floors import FLOORS

    lay = RunLayout(sub)
    keep = _kept(sub)
    keep_tables = {"predictions": {lay.table("predictions", "predictor").name},
                   "diagnostics": {lay.table("diagnostics", m).name for m in FLOORS}}
    for p in sub.iterdir():
        if p.name.startswith("."):
            continue
        if p.name not in keep:
            clear_outputs([p])
        elif p.name in keep_tables and p.is_dir():
            clear_outputs([f for f in p.iterdir() if f.name not in keep_tables[p.name]
                           and not (p.name == "diagnostics" and f.name.startswith("sa__"))])


def add_predictors(run_dir: str | Path, table: dict, config_dir: Path, device: str = "auto", seed: int = 0,
                   evaluate_kw: dict | None = None, calibrate_kw: dict | None = None, quiet: bool = False) -> dict:
    """The pipeline's ``predictors`` stage: import (or run) and assess every ``[predictors.NAME]``.

    A predictor whose :func:`source_manifest` matches the one in its folder keeps its predictions, and what of
    its floors and SA variants their own manifests show unchanged (module docstring); any other is imported
    afresh (its folder replaced). A folder of RUN_DIR/predictors not in ``table`` is removed.

    Returns {NAME: :func:`assess_predictor` result}."""
    from satp.stages.imported import cache_python_predictor, import_predictions

    check_predictors("[predictors]", table)
    files = predictor_files(table, Path(config_dir))
    lay = RunLayout(run_dir)
    if lay.predictors_root.is_dir():
        clear_outputs([p for p in lay.predictors_root.iterdir() if p.name not in table and not p.name.startswith(".")])
    out = {}
    for name, t in table.items():
        sub = lay.imported(name)
        manifest = source_manifest(run_dir, t, files.get(name))
        mpath = sub / SOURCE_MANIFEST
        if manifest_matches(mpath, manifest) and RunLayout(sub).predictor_source.exists() and RunLayout(sub).cache.is_dir():
            _keep_reusable(sub)
            if not quiet:
                say(f"[predictors {name}] predictions up to date, kept")
        else:
            if t["source"] == "file":
                import_predictions(run_dir, files[name], name, force=True, quiet=quiet)
            else:
                cache_python_predictor(run_dir, t["source"], name, t.get("kwargs"), force=True, quiet=quiet)
            write_json(mpath, manifest)
        out[name] = assess_predictor(run_dir, name, device=device, seed=seed, evaluate_kw=evaluate_kw,
                                     calibrate_kw=calibrate_kw, quiet=quiet)
    return out

"""``satp assess``: how well does a trained run know its errors on a recording it has never seen?

``assess(RUN, RAW, dataset, OUT)`` takes a trained run (a ``satp run`` out
folder or its ``run/`` folder) and a raw SinD or INTERACTION recording, and
runs every trained method of the run on it, **training nothing**:

``OUT/data/``      the recording ingested, resampled and windowed with the run's own
                   settings (hz, max_gap, history, future, max_agents, graph radius and
                   hops, target policy), every sample in split ``test``
``OUT/run/``       ``run.json`` (data_dir -> OUT/data; ``assessment``: the trained run,
                   its checkpoint hashes, the settings), ``cache/`` (the frozen
                   predictor's stage-1 cache of the new data), ``joint/cache/``,
                   ``predictions/``, ``diagnostics/`` (usual schemas), ``metrics.parquet``
                   (Tables I-VI of the new data's test split)
``OUT/report/``    ``index.html``, titled with the data's name
``OUT/manifests/`` ``<step>.json`` per step: hashes of the raw input, the run's
                   checkpoints, the settings and the code; a step whose key is unchanged
                   is skipped, so a second call recomputes nothing
``OUT/assess.json`` the last call: status and seconds per step, settings, fit checks;
``OUT/assess.log`` one line per step and call.

Steps: ingest -> resample -> windows -> fit -> predictor -> sa -> floors -> joint
-> mu -> mc_dropout -> ensemble -> ae -> evaluate -> report (methods the run did
not train are skipped as ``disabled``). ``satp query OUT`` sees every view.
The no-learning floors of :mod:`satp.stages.floors` are computed on the new data; the
fitted floor keeps no model in a run, so its regressions are fitted again,
deterministically, on the trained run's own training rows (never on the new data).

A recording that does not fit the run stops with a ``ValueError`` naming what
does not fit (the CLI prints it as ``error: ...``, exit code 2):

* its frame rate cannot be put on the run's grid (raw samples further apart
  than the run's ``resample.max_gap``, or timestamps not in milliseconds);
* no agent is observed long enough for one window (history + future frames);
* its coordinates are not in the run's metres: the models see positions
  relative to each sample's origin only (windows are translation-normalised, so
  an absolute offset such as INTERACTION's x ~ 1000 m is harmless), so what is
  checked is the scale of motion in that frame, the 95th percentile of an
  agent's movement per grid step, against the run's training windows
  (:data:`SCALE_FACTOR`: accepted within 1/20 to 20 times; centimetres, pixels
  or degrees fall outside).

Settings (``overrides``, ``--set TABLE.KEY=VALUE`` as in ``satp run``):
:data:`OVERRIDABLE` may be changed; :data:`FIXED` are refused unless equal to
the trained value, because the trained models would not match them.
"""

from __future__ import annotations

import inspect
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import polars as pl

from satp.contracts.layout import DataLayout, OutFolders, OutLayout, RunLayout
from satp.pipeline.stages import clear_outputs
from satp.stages.baselines import REGISTRY
from satp import console
from satp.contracts.paths import RUN_JSON_VERSION, record_path
from satp.io import code_version, file_hash, make_manifest, manifest_matches, read_json, tree_hash, write_json

DATASETS = ("sind", "interaction")
DATASET_DISPLAY = {"sind": "SinD", "interaction": "INTERACTION"}
WINDOW_KEYS = ("history", "future", "stride", "max_agents", "neighbor_radius", "max_hop", "target_policy")
#: ``--set`` keys that may differ from the run (they change which windows are cut, not what the models expect).
OVERRIDABLE = {"windows.stride": int, "resample.max_gap": float, "evaluate.n_boot": int, "evaluate.seed": int}
#: ``--set`` keys the trained models fix (refused unless equal to the trained value).
FIXED = ("resample.hz", *(f"windows.{k}" for k in WINDOW_KEYS if k != "stride"))
SCALE_FACTOR = 20.0  # accepted ratio of motion scales (new / training), either way
SCALE_ROWS = 100_000  # training cache rows sampled for the reference scale
BASELINES = tuple(REGISTRY)
DEFAULT_MAX_GAP = 0.5  # s, satp.data.resample's default, when the run did not record its own


# --------------------------------------------------------------------------------------
# The trained run
# --------------------------------------------------------------------------------------
@dataclass
class TrainedRun:
    """What assess reads from a trained run (nothing in it is ever written).

    Attributes:
        run: the RUN_DIR; data: its DATA_DIR (None when absent); meta: the predictor checkpoint's meta.
        sa_variants: two-stage SA variants with a best.pt; joint_variant: the ``-joint`` one or None.
        baselines: trained baselines among :data:`BASELINES`; checkpoints: {name: SHA-256}.
        floors: {"methods", "seed", "key"} of the run's no-learning floors (RUN/floors.manifest.json) or None.
    """

    run: Path
    data: Path | None
    meta: dict
    sa_variants: list[str]
    joint_variant: str | None
    baselines: list[str]
    checkpoints: dict[str, str]
    floors: dict | None = None

    @property
    def name(self) -> str:
        return self.run.parent.name if self.run.name == "run" else self.run.name


def open_run(run: str | Path) -> TrainedRun:
    """Read a trained run: ``run`` is a RUN_DIR or a ``satp run`` out folder with ``run/`` inside."""
    from satp.stages.baselines import available_methods
    from satp.contracts.paths import run_data_dir
    from satp.engine.training import load_checkpoint

    run = Path(run)
    if OutLayout(run).run.joinpath("predictor").is_dir() and not RunLayout(run).predictor.is_dir():
        run = OutLayout(run).run
    best = RunLayout(run).predictor_checkpoint()
    if not best.exists():
        raise FileNotFoundError(f"{best}: not a trained run (no predictor checkpoint); give a `satp run` out "
                                "folder or its run/ folder")
    try:
        data = run_data_dir(run, required=False)
    except FileNotFoundError:
        data = None
    methods = available_methods(run)
    sa = [m[3:] for m in methods if m.startswith("sa:")]
    joint = RunLayout(run).joint / "best.pt"
    joint_variant = load_checkpoint(joint)["meta"]["variant"] if joint.exists() else None
    tr = TrainedRun(run, data, dict(load_checkpoint(best)["meta"]), sa, joint_variant,
                    [m for m in BASELINES if m in methods], {})
    tr.checkpoints = _checkpoint_hashes(tr)
    fman = RunLayout(run).floors_manifest
    if fman.exists():
        f = read_json(fman)
        tr.floors = {"methods": list(f["params"]["methods"]), "seed": int(f["params"].get("seed", 0)), "key": f["key"]}
    return tr


def _checkpoint_hashes(tr: TrainedRun) -> dict[str, str]:
    """{name: SHA-256} of every checkpoint assess uses (mc_dropout: its config; it is the predictor)."""
    r = tr.run
    files = {"predictor": RunLayout(r).predictor_checkpoint()}
    files.update({f"sa/{v}": RunLayout(r).sa_root / v / "best.pt" for v in tr.sa_variants})
    if tr.joint_variant:
        files["joint"] = RunLayout(r).joint / "best.pt"
    for b in tr.baselines:
        home = RunLayout(r).baseline(b)  # files in a sub-folder (ensemble members) are keyed "<b>/<folder>"
        files.update({b if p.parent == home else f"{b}/{p.parent.name}": p for p in REGISTRY[b].checkpoints(RunLayout(r))})
    return {k: file_hash(p) for k, p in files.items()}


def trained_settings(tr: TrainedRun) -> tuple[dict, dict]:
    """-> (settings {resample: {hz (Hz), max_gap (s)}, windows: {...}, evaluate: {n_boot, seed}}, {key: source}).

    The windowing settings are those the predictor was trained on (its checkpoint's
    ``windows_meta``; graph radius (m) and hops from the checkpoint itself); max_gap from the
    run's ``tracks_2hz/manifest.json``; n_boot and seed from its ``metrics.manifest.json``.
    """
    wm, src = tr.meta["windows_meta"], {}
    ckpt = f"windows_meta of {RunLayout(tr.run).predictor_checkpoint()}"
    windows = {k: wm[k] for k in WINDOW_KEYS}
    windows.update(neighbor_radius=float(tr.meta["radius"]), max_hop=int(tr.meta["max_hop"]))
    src.update({f"windows.{k}": ckpt for k in WINDOW_KEYS} | {"resample.hz": ckpt})
    resample = {"hz": float(wm.get("hz", 2.0)), "max_gap": DEFAULT_MAX_GAP}
    rman = DataLayout(tr.data).tracks_2hz / "manifest.json" if tr.data else None
    if rman is not None and rman.exists():
        resample["max_gap"] = float(read_json(rman)["params"]["max_gap"])
        src["resample.max_gap"] = str(rman)
    else:
        src["resample.max_gap"] = f"default {DEFAULT_MAX_GAP} s (the run records none)"
    evaluate = {"n_boot": 200, "seed": 0}
    eman = RunLayout(tr.run).metrics_manifest
    if eman.exists():
        p = read_json(eman).get("params", {})
        evaluate = {"n_boot": int(p.get("n_boot", 200)), "seed": int(p.get("seed", 0))}
        src.update({"evaluate.n_boot": str(eman), "evaluate.seed": str(eman)})
    return {"resample": resample, "windows": windows, "evaluate": evaluate}, src


def apply_settings(settings: dict, overrides: list[str] | tuple[str, ...], sources: dict | None = None) -> dict:
    """A copy of ``settings`` with ``TABLE.KEY=VALUE`` overrides; a key the models fix is refused (ValueError)."""
    from satp.pipeline.runner import parse_override

    out = {t: dict(v) for t, v in settings.items()}
    for item in overrides:
        parts, value = parse_override(item)
        key = ".".join(parts)
        table, _, name = key.partition(".")
        if key in FIXED:
            if value != out[table][name]:
                where = (sources or {}).get(key, "the trained run")
                raise ValueError(f"--set {item}: refused: the run's models were trained with {key} = "
                                 f"{out[table][name]!r} ({where}) and would not match another value; "
                                 f"what may be set: {', '.join(OVERRIDABLE)}")
        elif key in OVERRIDABLE:
            kind = OVERRIDABLE[key]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or (kind is int and value != int(value)):
                raise ValueError(f"--set {item}: {key} must be {'an integer' if kind is int else 'a number'}")
            if value < (1 if key == "windows.stride" else 0) or (key == "resample.max_gap" and value == 0):
                raise ValueError(f"--set {item}: {key} must be positive")
            out[table][name] = kind(value)
        else:
            raise ValueError(f"--set {item}: unknown setting {key!r}; what may be set: {', '.join(OVERRIDABLE)} "
                             f"(fixed by the trained models: {', '.join(FIXED)})")
    return out


# --------------------------------------------------------------------------------------
# Fit checks (each raises ValueError with one line saying what does not fit)
# --------------------------------------------------------------------------------------
def check_frame_rate(data_dir: Path, hz: float, max_gap: float, raw: Path) -> dict:
    """The raw recording's sampling step (median over every track's consecutive samples, s) fits the grid.

    Returns {raw_step_s, raw_hz, grid_hz, max_gap_s}; raises ValueError when the step is longer than
    ``max_gap`` (the resampler would drop the grid points between samples) or shorter than 1 ms.
    """
    from satp.contracts.tables import scan

    try:
        lf = scan(DataLayout(data_dir).tracks)
    except FileNotFoundError:
        lf = None
    if lf is None or not lf.select(pl.len()).collect().item():
        raise ValueError(f"{raw}: no track rows were ingested ({_rejections(data_dir)}; see "
                         f"{data_dir / 'ingest_report.json'})")
    dt = (lf.sort("record", "track_id", "t").select(pl.col("t").diff().over("record", "track_id").alias("dt"))
          .filter(pl.col("dt") > 0).select(pl.col("dt").median(), pl.len()).collect())
    step, n = dt.row(0)
    if not n or step is None:
        raise ValueError(f"{raw}: no track has two samples, so there is nothing to resample")
    res = {"raw_step_s": round(float(step), 6), "raw_hz": round(1.0 / float(step), 3), "grid_hz": hz,
           "max_gap_s": max_gap}
    if step > max_gap + 1e-9:
        raise ValueError(f"{raw}: recorded at {1 / step:.3g} Hz (median {step:.3f} s between a track's samples), "
                         f"which cannot be resampled to the run's {hz:g} Hz grid: it interpolates only across gaps "
                         f"of at most {max_gap:g} s (resample.max_gap); --set resample.max_gap={step:.3g} would "
                         "interpolate across them")
    if step < 1e-3:
        raise ValueError(f"{raw}: timestamps imply {1 / step:.3g} Hz (median {step * 1e3:.3g} ms between a track's "
                         "samples); is timestamp_ms really in milliseconds?")
    return res


def _rejections(data_dir: Path) -> str:
    """'N rows read, M rejected (reason: count, ...)' from DATA_DIR/ingest_report.json."""
    path = DataLayout(data_dir).ingest_report
    if not path.exists():
        return "no ingest report"
    files = read_json(path).get("files", {}).values()
    reasons: dict[str, int] = {}
    for f in files:
        for k, n in f.get("reasons", {}).items():
            reasons[k] = reasons.get(k, 0) + int(n)
    top = ", ".join(f"{k}: {n}" for k, n in sorted(reasons.items(), key=lambda kv: -kv[1])[:3])
    return (f"{sum(int(f.get('rows_read', 0)) for f in files)} rows read, "
            f"{sum(int(f.get('rows_rejected', 0)) for f in files)} rejected" + (f" ({top})" if top else ""))


def longest_track(data_dir: Path) -> int:
    """Most consecutive grid frames any track of DATA_DIR/tracks_2hz is observed at."""
    from satp.contracts.tables import scan

    try:
        lf = scan(DataLayout(data_dir).tracks_2hz)
    except FileNotFoundError:
        return 0
    g = ("record", "track_id")
    runs = (lf.select(*g, "frame").sort(*g, "frame")
            .with_columns((pl.col("frame").diff().over(g) != 1).fill_null(True).alias("new"))
            .with_columns(pl.col("new").cum_sum().over(g).alias("run"))
            .group_by(*g, "run").len().select(pl.col("len").max()).collect())
    return int(runs.item() or 0)


def _window_need(w: dict) -> int:
    """Consecutive frames one target agent needs (policy full: history + future; t0: t0 and one future frame)."""
    return w["history"] + w["future"] if w["target_policy"] == "full" else 2


def check_length(data_dir: Path, w: dict, hz: float, raw: Path, targets: int | None = None) -> int:
    """Raise ValueError when no agent is observed long enough for one window; return the longest track (frames)."""
    longest, need = longest_track(data_dir), _window_need(w)
    span = f"{w['history']} history frames incl. t0 + {w['future']} future frames at {hz:g} Hz"
    if longest < need:
        raise ValueError(f"{raw}: no agent is observed long enough for one window: the run's windows need an agent "
                         f"at {need} consecutive grid frames ({span}, {(need - 1) / hz:g} s) and the longest track "
                         f"here has {longest} ({max(longest - 1, 0) / hz:g} s)")
    if targets == 0:
        raise ValueError(f"{raw}: no window fits: the longest track has {longest} consecutive frames at {hz:g} Hz "
                         f"({span} needed), but no window start (every {w['stride']} frames, windows.stride) "
                         "falls inside it; try --set windows.stride=1")
    return longest


def motion_scale(hist: np.ndarray, fut: np.ndarray, hmask: np.ndarray | None = None,
                 fmask: np.ndarray | None = None) -> np.ndarray:
    """Lengths (m) of the observed per-grid-step movements of agents: hist (M, T_h, 2), fut (M, T_f, 2)."""
    xy = np.concatenate([hist, fut], 1)
    d = np.linalg.norm(np.diff(xy, axis=1), axis=-1)
    if hmask is None:
        return d.ravel()
    m = np.concatenate([hmask, fmask], 1)
    return d[m[:, 1:] & m[:, :-1]]


def reference_scale(run_dir: Path) -> float | None:
    """95th percentile (m) of the movement per grid step of the run's training agents (RUN/cache, split train)."""
    from satp.contracts.cache_store import CacheStore

    if not (RunLayout(run_dir).cache / "meta.json").exists():
        return None
    store = CacheStore(RunLayout(run_dir).cache)
    rows = store.rows("train")
    if not len(rows):
        return None
    rows = rows[np.linspace(0, len(rows) - 1, min(len(rows), SCALE_ROWS)).astype(np.int64)]
    d = motion_scale(np.asarray(store.array("hist")[rows]), np.asarray(store.array("gt")[rows]))
    return float(np.percentile(d, 95))


def windows_scale(windows_dir: Path, chunk: int = 1024) -> float:
    """95th percentile (m) of the movement per grid step of the target agents of a windows folder."""
    from satp.contracts.window_store import WindowStore

    store = WindowStore(windows_dir)
    a, parts = store.array, []
    for s in range(0, len(store), chunk):
        sl = slice(s, s + chunk)
        t = np.asarray(a("target")[sl])
        hist = np.asarray(a("hist_xy")[sl]).transpose(0, 3, 2, 1)[t]
        fut = np.asarray(a("fut_xy")[sl]).transpose(0, 3, 2, 1)[t]
        hm = np.asarray(a("features")[sl][:, 3]).transpose(0, 2, 1)[t] > 0.5
        fm = np.asarray(a("fut_mask")[sl]).transpose(0, 2, 1)[t]
        parts.append(motion_scale(hist, fut, hm, fm))
    d = np.concatenate(parts) if parts else np.zeros(0)
    return float(np.percentile(d, 95)) if d.size else 0.0


def check_scale(new: float, ref: float | None, hz: float, raw: Path) -> dict:
    """Raise ValueError when the new data's motion scale is outside 1/SCALE_FACTOR..SCALE_FACTOR of the run's."""
    res = {"step_p95_m": round(new, 6), "train_step_p95_m": None if ref is None else round(ref, 6),
           "accepted_ratio": [1 / SCALE_FACTOR, SCALE_FACTOR]}
    if ref is None or ref <= 0:
        res["note"] = "no reference: the run has no cache of its training windows"
        return res
    ratio = new / ref
    res["ratio"] = round(ratio, 6)
    if not (1 / SCALE_FACTOR <= ratio <= SCALE_FACTOR):
        raise ValueError(f"{raw}: coordinates do not look like the run's metres: the 95th percentile of an agent's "
                         f"movement per {1 / hz:g} s grid step is {new:.4g} here against {ref:.4g} m in the run's "
                         f"training windows (ratio {ratio:.3g}, accepted {1 / SCALE_FACTOR:g} to {SCALE_FACTOR:g}); "
                         "is the recording in another unit (cm, pixels, degrees)?")
    return res


def ingest_notes(data_dir: Path) -> list[str]:
    """What the ingest report says the new data lacks: missing optional columns and agent types set to unknown."""
    rep = read_json(DataLayout(data_dir).ingest_report)
    notes = []
    for key, f in sorted(rep.get("files", {}).items()):
        if f.get("missing_optional_columns"):
            cols = ", ".join(f["missing_optional_columns"])
            unk = " (assessed as agent_type = unknown)" if "agent_type" in f["missing_optional_columns"] else ""
            notes.append(f"{key}: missing optional column(s) {cols}{unk}")
        elif f.get("reasons", {}).get("unknown_agent_type"):
            notes.append(f"{key}: {f['reasons']['unknown_agent_type']} row(s) with an unknown agent type "
                         "(assessed as agent_type = unknown)")
    for key, r in sorted(rep.get("records", {}).items()):
        if r.get("skipped"):
            notes.append(f"{key}: skipped by ingest ({r.get('error') or 'see the ingest report'})")
        if r.get("missing"):
            notes.append(f"{key}: missing {', '.join(r['missing'])}")
    return notes


# --------------------------------------------------------------------------------------
# Steps
# --------------------------------------------------------------------------------------
@dataclass
class _Ctx(OutFolders):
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


@dataclass(frozen=True)
class _Step:
    name: str
    deps: tuple[str, ...]
    body: Callable[[_Ctx], dict]
    outputs: Callable[[_Ctx], list[Path]]
    inputs: Callable[[_Ctx], dict] = lambda c: {}
    params: Callable[[_Ctx], dict] = lambda c: {}
    enabled: Callable[[_Ctx], bool] = lambda c: True
    clear: Callable[[_Ctx], list[Path]] | None = None  # default: outputs


def _ingest(c: _Ctx) -> dict:
    from satp.data import ingest

    _remove([c.data])
    summary = getattr(ingest, f"ingest_{c.dataset}")(c.raw, c.data)
    files = sorted(DataLayout(c.data).tracks.glob("*/*/*.parquet"))
    unknown = sum(int((pl.read_parquet(p, columns=["agent_type"])["agent_type"] == "unknown").sum()) for p in files)
    rep = read_json(DataLayout(c.data).ingest_report)
    recs = {k: v for k, v in rep["records"].items() if v["dataset"] == c.dataset}
    return {"records": sorted(k.split("/", 1)[1] for k in recs),
            "locations": sorted({v["location"] for v in recs.values() if "tracks" in v.get("tables", ["tracks"])}),
            "rows_written": int(summary.get("rows_written", 0)), "rows_rejected": int(summary.get("rows_rejected", 0)),
            "unknown_agent_type_rows": unknown, "notes": ingest_notes(c.data)}


def _resample(c: _Ctx) -> dict:
    from satp.data.resample import resample

    r = c.settings["resample"]
    fit = check_frame_rate(c.data, r["hz"], r["max_gap"], c.raw)
    res = resample(c.data, hz=r["hz"], max_gap=r["max_gap"], force=True)
    return {"frame_rate": fit, "rows_out": res["rows_out"]}


def _windows(c: _Ctx) -> dict:
    from satp.data.windows import build_windows

    w, hz = c.settings["windows"], c.settings["resample"]["hz"]
    check_length(c.data, w, hz, c.raw)
    test_only = {"require_splits": ()} if "require_splits" in inspect.signature(build_windows).parameters else {}
    rep = build_windows(c.data, **w, splits={"test_only": [c.dataset]}, force=True, **test_only)
    longest = check_length(c.data, w, hz, c.raw, targets=rep["targets"])
    return {"samples": rep["n_samples"], "targets": rep["targets"], "agents_dropped": rep["agents_dropped"],
            "longest_track_frames": longest, "records_too_short": rep["records_too_short"]}


def _fit(c: _Ctx) -> dict:
    new = windows_scale(DataLayout(c.data).windows)
    return check_scale(new, reference_scale(c.trained.run), c.settings["resample"]["hz"], c.raw)


def _predictor(c: _Ctx) -> dict:
    from satp.stages.cache import build_cache_for

    res = build_cache_for(c.trained.run, c.data, c.run, c.device, force=True, quiet=True)
    return {m: res[m]["metrics"].get("test", {}) for m in ("predictor", "cv")}


def _sa(c: _Ctx) -> dict:
    from satp.stages.sa import diagnose_cache

    return {v: diagnose_cache(c.trained.run, v, RunLayout(c.run).cache, c.run, c.device)["summary"].get("test", {})
            for v in c.trained.sa_variants}


def _joint(c: _Ctx) -> dict:
    from satp.stages.cache import cache_predictor
    from satp.stages.sa import diagnose_cache
    from satp.engine.frozen import load_joint_adapter

    adapter, meta = load_joint_adapter(c.trained.run, c.device)
    res = cache_predictor(adapter, DataLayout(c.data).windows, RunLayout(c.run).joint / "cache", c.run, "joint", "default",
                          meta={"joint_checkpoint_hash": meta["checkpoint_hash"], "lambda": meta["lambda"]}, quiet=True)
    diag = diagnose_cache(c.trained.run, c.trained.joint_variant, RunLayout(c.run).joint / "cache", c.run, c.device)
    return {"joint": res["metrics"].get("test", {}), c.trained.joint_variant: diag["summary"].get("test", {})}


def _floors(c: _Ctx) -> dict:
    """The run's no-learning floors on the new cache (module docstring of :mod:`satp.stages.floors`).

    floor_speed / floor_accel / floor_path need no training. The fitted floors (floor_fitted,
    floor_gbt) keep no model in the run: their gradient-boosted regressions are fitted again,
    deterministically, on exactly the trained run's own training cache rows (the same models as the
    run's), never on the new data.
    """
    from satp.stages import floors as F
    from satp.contracts.cache_store import CacheStore
    from satp.contracts.outputs import write_diagnostics
    from satp.contracts.window_store import WindowStore

    store = CacheStore(RunLayout(c.run).cache)
    methods = c.trained.floors["methods"]
    est, _ = F.floor_estimates(methods, store, WindowStore(DataLayout(c.data).windows), _fitted_floors(c, methods))
    index = store.index.sort("row")
    meta = {"stage": "floors", "trained_floors_key": c.trained.floors["key"], "features": list(F.FEATURES)}
    out = {}
    for m in methods:
        e = est[m]
        path = write_diagnostics(c.run, m, "default", "predictor", "default", index, e, e.mean(1), e[:, -1], meta)
        out[m] = c.rel(path)
    return out


def _fitted_floors(c: _Ctx, methods) -> dict:
    """{fitted floor: its per-step regressors}, fitted on the trained run's training cache rows (its seed)."""
    from satp.stages import floors as F
    from satp.contracts.cache_store import CacheStore
    from satp.contracts.window_store import WindowStore

    fitted = [m for m in methods if m in F.FITTED]
    if not fitted:
        return {}
    if c.trained.data is None:
        raise FileNotFoundError(f"{RunLayout(c.trained.run).run_json}: the run's data folder is missing; {fitted[0]} needs "
                                "its training windows")
    old = CacheStore(RunLayout(c.trained.run).cache)
    win = WindowStore(DataLayout(c.trained.data).windows)
    seed = c.trained.floors["seed"]
    return {m: F.fitted_models(m, old, F.floor_matrix(m, old, win), seed)[0] for m in fitted}


def _baseline(name: str) -> Callable[[_Ctx], dict]:
    def body(c: _Ctx) -> dict:
        from satp.stages.baselines import diagnose
        from satp.engine.training import seed_everything

        seed_everything(c.settings["evaluate"]["seed"])  # MC dropout samples: same seed, same tables
        out = diagnose(c.trained.run, name, c.device, splits=("test",), data_dir=c.data, out_dir=c.run)
        return {k: c.rel(Path(v)) for k, v in out.items()}

    return body


def _evaluate(c: _Ctx) -> dict:
    from satp.eval.evaluate import evaluate

    e = c.settings["evaluate"]
    df = evaluate(c.run, n_boot=e["n_boot"], seed=e["seed"])
    t1 = df.filter((pl.col("paper_table") == "I") & (pl.col("agent_group") == "all"))
    sas: dict[str, dict] = {}
    for r in t1.sort("method", "variant", "dataset", "error_kind").iter_rows(named=True):
        sas.setdefault(f"{r['method']}/{r['variant']}", {})[r["error_kind"]] = r["sas"]
    return {"rows": df.height, "sas_table_I": sas}


def data_name(c: _Ctx) -> str:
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


def report_title(c: _Ctx) -> str:
    return (f"{data_name(c)} ({DATASET_DISPLAY.get(c.dataset, c.dataset)}): "
            f"self-aware trajectory prediction assessed with run {c.trained.name}")


def _report(c: _Ctx) -> dict:
    from satp.report import build_report

    title = report_title(c)
    if "title" in inspect.signature(build_report).parameters:
        path = build_report(c.run, c.report, title=title)
    else:
        path = build_report(c.run, c.report)
        _retitle(path, title)
    return {"report": c.rel(path), "title": title}


def _retitle(path: Path, title: str) -> None:
    """Put ``title`` into an HTML page's <title> and first <h1>."""
    from html import escape

    from satp.io import atomic_path

    html = path.read_text(encoding="utf-8")
    html = re.sub(r"<title>.*?</title>", lambda m: f"<title>{escape(title)}</title>", html, count=1, flags=re.S)
    html = re.sub(r"<h1>.*?</h1>", lambda m: f"<h1>{escape(title)}</h1>", html, count=1, flags=re.S)
    with atomic_path(path) as tmp:
        tmp.write_text(html, encoding="utf-8")


def _ckpts(*prefixes: str) -> Callable[[_Ctx], dict]:
    return lambda c: {k: v for k, v in c.trained.checkpoints.items() if k.split("/")[0] in prefixes}


def _tables(kind: str, *names: str) -> Callable[[_Ctx], list[Path]]:
    return lambda c: [c.run / kind / f"{n}__default.parquet" for n in names]


def _both(*fns: Callable[[_Ctx], list[Path]]) -> Callable[[_Ctx], list[Path]]:
    return lambda c: [p for f in fns for p in f(c)]


def _sa_files(c: _Ctx, joint: bool) -> list[Path]:
    return sorted(p for p in (RunLayout(c.run).diagnostics).glob("sa__*.parquet") if p.stem.endswith("-joint") == joint)


_BASELINE_TABLES = {b.name: _both(_tables("predictions", *([b.name] if b.predictions else [])),
                                   _tables("diagnostics", *b.diagnostics)) for b in REGISTRY.values()}
_METHOD_STEPS = ("predictor", "sa", "floors", "joint", *BASELINES)

STEPS: list[_Step] = [
    _Step("ingest", (), _ingest, lambda c: [DataLayout(c.data).tracks, DataLayout(c.data).ingest_report],
          inputs=lambda c: {"raw": tree_hash(c.raw)}, params=lambda c: {"dataset": c.dataset},
          clear=lambda c: [c.data]),
    _Step("resample", ("ingest",), _resample, lambda c: [DataLayout(c.data).tracks_2hz],
          params=lambda c: c.settings["resample"]),
    _Step("windows", ("resample",), _windows, lambda c: [DataLayout(c.data).windows],
          params=lambda c: {**c.settings["windows"], "splits": {"test_only": [c.dataset]}}),
    _Step("fit", ("windows",), _fit, lambda c: [],
          inputs=lambda c: {"train_cache": _cache_key(c.trained.run)}, params=lambda c: {"factor": SCALE_FACTOR}),
    _Step("predictor", ("fit",), _predictor,
          lambda c: [RunLayout(c.run).cache, *_tables("predictions", "predictor", "cv")(c)],
          inputs=_ckpts("predictor"), params=lambda c: {"device": _device_type(c.device)}),
    _Step("sa", ("predictor",), _sa,
          lambda c: [RunLayout(c.run).diagnostics / f"sa__{v}.parquet" for v in c.trained.sa_variants],
          inputs=_ckpts("sa"), params=lambda c: {"device": _device_type(c.device)},
          enabled=lambda c: bool(c.trained.sa_variants), clear=lambda c: _sa_files(c, False)),
    _Step("floors", ("predictor",), _floors,
          lambda c: [RunLayout(c.run).diagnostics / f"{m}__default.parquet" for m in c.trained.floors["methods"]],
          inputs=lambda c: {"trained_floors": c.trained.floors["key"]},
          enabled=lambda c: c.trained.floors is not None,
          clear=lambda c: sorted((RunLayout(c.run).diagnostics).glob("floor_*__default.parquet"))),
    _Step("joint", ("fit",), _joint,
          lambda c: [RunLayout(c.run).joint, *_tables("predictions", "joint")(c),
                     RunLayout(c.run).diagnostics / f"sa__{c.trained.joint_variant}.parquet"],
          inputs=_ckpts("joint"), params=lambda c: {"device": _device_type(c.device)},
          enabled=lambda c: c.trained.joint_variant is not None,
          clear=lambda c: [RunLayout(c.run).joint, *_tables("predictions", "joint")(c), *_sa_files(c, True)]),
    *[_Step(b, ("fit",), _baseline(b), _BASELINE_TABLES[b],
            inputs=_ckpts(b, *(("predictor",) if REGISTRY[b].uses_predictor else ())),
            params=lambda c: {"device": _device_type(c.device), "seed": c.settings["evaluate"]["seed"]},
            enabled=lambda c, b=b: b in c.trained.baselines)
      for b in BASELINES],
    _Step("evaluate", _METHOD_STEPS, _evaluate, lambda c: [RunLayout(c.run).metrics, RunLayout(c.run).metrics_manifest],
          params=lambda c: c.settings["evaluate"],
          enabled=lambda c: bool(c.trained.sa_variants or c.trained.joint_variant or c.trained.baselines
                                 or c.trained.floors)),
    _Step("report", ("evaluate", *_METHOD_STEPS), _report, lambda c: [c.report / "index.html"],
          params=lambda c: {"title": report_title(c)}, clear=lambda c: [c.report]),
]
STEP_NAMES = [s.name for s in STEPS]


def _cache_key(run_dir: Path) -> str:
    from satp.stages.sa import cache_hash

    return cache_hash(RunLayout(run_dir).cache) if (RunLayout(run_dir).cache / "meta.json").exists() else "none"


def _device_type(device: str) -> str:
    from satp.device import resolve

    return resolve(device).type


_remove = clear_outputs


# --------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------
def _log(out: Path, msg: str) -> None:
    """One line to OUT/assess.log (timestamped) and to the terminal unless quiet."""
    out.mkdir(parents=True, exist_ok=True)
    with open(OutLayout(out).assess_log, "a", encoding="utf-8") as f:
        f.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {msg}\n")
    console.say(msg)


def _run_step(c: _Ctx, step: _Step, force: bool) -> tuple[str, float]:
    """Run one step unless its manifest key matches and its outputs exist; -> (status, seconds)."""
    man_path = OutLayout(c.out).manifests / f"{step.name}.json"
    if not step.enabled(c):
        _remove([*(step.clear or step.outputs)(c), man_path])
        return "disabled", 0.0
    inputs = {**{d: c.keys[d] for d in step.deps if d in c.keys}, **step.inputs(c)}
    manifest = make_manifest(f"assess-{step.name}", inputs, step.params(c))
    c.keys[step.name] = manifest["key"]
    if not force and manifest_matches(man_path, manifest) and all(p.exists() for p in step.outputs(c)):
        c.results[step.name] = read_json(man_path).get("result", {})
        _log(c.out, f"[{step.name}] up to date, skipped")
        return "skipped", 0.0
    man_path.unlink(missing_ok=True)
    _remove((step.clear or step.outputs)(c))
    _log(c.out, f"[{step.name}] running")
    t0 = time.perf_counter()
    try:
        c.results[step.name] = manifest["result"] = step.body(c)
    except BaseException as e:
        _log(c.out, f"[{step.name}] FAILED after {time.perf_counter() - t0:.1f} s: {type(e).__name__}: {e}")
        raise
    seconds = time.perf_counter() - t0
    manifest["seconds"] = round(seconds, 3)
    write_json(man_path, manifest)
    _log(c.out, f"[{step.name}] done in {seconds:.1f} s")
    return "ran", seconds


def _clear_after(c: _Ctx, i: int) -> None:
    """After a failed step ``i``: remove what later steps wrote for earlier inputs (OUT never mixes two recordings)."""
    for step in STEPS[i + 1:]:
        _remove([*(step.clear or step.outputs)(c), OutLayout(c.out).manifests / f"{step.name}.json"])
    if i <= STEP_NAMES.index("predictor"):
        _remove([RunLayout(c.run).run_json])


def _record(c: _Ctx) -> dict:
    """The ``assessment`` entry of OUT/run/run.json: which trained run, checkpoints and settings were used."""
    return {"trained_run": record_path(c.trained.run, c.run), "raw": record_path(c.raw, c.run),
            "dataset": c.dataset, "checkpoints": c.trained.checkpoints, "settings": c.settings,
            "code_version": code_version()}


def write_assessment_json(c: _Ctx) -> None:
    """Write OUT/run/run.json (data_dir -> OUT/data, plus :func:`_record`) unless it already says exactly that."""
    path = RunLayout(c.run).run_json
    want = {"version": RUN_JSON_VERSION, "data_dir": record_path(c.data, c.run), "assessment": _record(c)}
    if path.exists() and read_json(path) == want:
        return
    write_json(path, want)  # one replace: run.json is never missing nor without its assessment


def assess(
    run: str | Path,
    raw: str | Path,
    dataset: str,
    out: str | Path,
    overrides: list[str] | tuple[str, ...] = (),
    name: str | None = None,
    device: str = "auto",
    force: bool = False,
    quiet: bool = False,
) -> dict:
    """Assess the trained run ``run`` on the raw recording ``raw`` into ``out`` (see the module docstring).

    Args:
        run: a RUN_DIR or a ``satp run`` out folder (read only).
        raw: the raw folder, as ``satp ingest <dataset>`` takes it (read only).
        dataset: ``sind`` or ``interaction`` (the raw layout).
        overrides: ``TABLE.KEY=VALUE`` (:data:`OVERRIDABLE`; :data:`FIXED` keys are refused).
        name: the data's name in the report title (default: its locations or folder name).
        force: recompute every step. quiet: nothing on the terminal (OUT/assess.log keeps every line).

    Returns {"status": {step: ran|skipped|disabled}, "seconds": {step: s}, "results": {step: result},
    "settings", "out", "data", "run", "report" (paths), "name", "notes" (ingest notes)}.
    Raises ValueError / OSError with one line when the inputs or the recording do not fit.
    """
    if dataset not in DATASETS:
        raise ValueError(f"--dataset {dataset!r}: expected one of {', '.join(DATASETS)}")
    raw, out = Path(raw), Path(out)
    if not raw.exists():
        raise FileNotFoundError(f"{raw}: no such raw folder")
    trained = open_run(run)
    from satp.commit import settle

    settle(trained.run)  # read as one state: a commit a killed writer left half done is finished first
    if trained.data is not None:
        settle(trained.data)
    if (out / "data").is_dir():
        settle(out / "data")
    if out.resolve() == trained.run.resolve() or trained.run.resolve() in out.resolve().parents:
        raise ValueError(f"--out {out}: inside the trained run {trained.run}; give a folder of its own")
    base, sources = trained_settings(trained)
    settings = apply_settings(base, overrides, sources)
    c = _Ctx(trained, raw, dataset, out, settings, device, name)
    status: dict[str, str] = {}
    seconds: dict[str, float] = {}
    with console.quiet(quiet):
        _log(out, f"satp {code_version()} assess {trained.run} on {raw} ({dataset}) -> {out}")
        for item in overrides:
            _log(out, f"override: --set {item}")
        try:
            for i, step in enumerate(STEPS):
                if step.name == "predictor":
                    write_assessment_json(c)
                status[step.name] = "failed"
                status[step.name], seconds[step.name] = _run_step(c, step, force)
        except BaseException:
            _clear_after(c, i)
            raise
        finally:
            _write_summary(c, status, seconds, sources)
        _log(out, "assess finished: " + ", ".join(f"{k}={v}" for k, v in status.items()))
    return {"status": status, "seconds": seconds, "results": c.results, "settings": settings, "out": str(out),
            "data": str(c.data), "run": str(c.run), "report": str(c.report / "index.html"), "name": data_name(c),
            "notes": c.results.get("ingest", {}).get("notes", [])}


def _write_summary(c: _Ctx, status: dict, seconds: dict, sources: dict) -> None:
    """OUT/assess.json: the last call (trained run, settings and their sources, status, seconds, results)."""
    write_json(OutLayout(c.out).assess_json, {
        "trained_run": c.rel(c.trained.run), "raw": c.rel(c.raw), "dataset": c.dataset, "name": data_name(c),
        "checkpoints": c.trained.checkpoints, "settings": c.settings, "settings_source": sources,
        "status": status, "seconds": {k: round(v, 3) for k, v in seconds.items()}, "results": c.results,
    })


__all__ = ["assess", "open_run", "trained_settings", "apply_settings", "check_frame_rate", "check_length",
           "check_scale", "motion_scale", "reference_scale", "windows_scale", "ingest_notes", "STEP_NAMES",
           "OVERRIDABLE", "FIXED", "TrainedRun"]

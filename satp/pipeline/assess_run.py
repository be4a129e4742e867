"""The trained run ``satp assess`` reads (never writes) and the settings it was trained with.

:func:`open_run` finds its checkpoints (:class:`TrainedRun`), :func:`trained_settings` the
resample, windowing and evaluation settings the models fix, and :func:`apply_settings` the
``--set TABLE.KEY=VALUE`` overrides: :data:`OVERRIDABLE` keys may change, :data:`FIXED` keys
are refused unless equal to the trained value. Every path comes from
:mod:`satp.contracts.layout`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from satp.contracts.layout import DataLayout, OutLayout, RunLayout
from satp.io import file_hash, read_json
from satp.pipeline.config import parse_override
from satp.stages.baselines import REGISTRY

DATASETS = ("sind", "interaction")
DATASET_DISPLAY = {"sind": "SinD", "interaction": "INTERACTION"}
WINDOW_KEYS = ("history", "future", "stride", "max_agents", "neighbor_radius", "max_hop", "target_policy")
#: ``--set`` keys that may differ from the run (they change which windows are cut, not what the models expect).
OVERRIDABLE = {"windows.stride": int, "resample.max_gap": float, "evaluate.n_boot": int, "evaluate.seed": int}
#: ``--set`` keys the trained models fix (refused unless equal to the trained value).
FIXED = ("resample.hz", *(f"windows.{k}" for k in WINDOW_KEYS if k != "stride"))
BASELINES = tuple(REGISTRY)
DEFAULT_MAX_GAP = 0.5  # s, satp.data.resample's default, when the run did not record its own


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

    @property
    def layout(self) -> RunLayout:
        return RunLayout(self.run)


def open_run(run: str | Path) -> TrainedRun:
    """Read a trained run: ``run`` is a RUN_DIR or a ``satp run`` out folder with ``run/`` inside."""
    from satp.stages.baselines import available_methods
    from satp.contracts.paths import run_data_dir
    from satp.engine.training import load_checkpoint

    run = Path(run)
    if RunLayout(OutLayout(run).run).predictor.is_dir() and not RunLayout(run).predictor.is_dir():
        run = OutLayout(run).run
    lay = RunLayout(run)
    best = lay.predictor_checkpoint()
    if not best.exists():
        raise FileNotFoundError(f"{best}: not a trained run (no predictor checkpoint); give a `satp run` out "
                                "folder or its run/ folder")
    try:
        data = run_data_dir(run, required=False)
    except FileNotFoundError:
        data = None
    methods = available_methods(run)
    sa = [m[3:] for m in methods if m.startswith("sa:")]
    joint = lay.joint_checkpoint
    joint_variant = load_checkpoint(joint)["meta"]["variant"] if joint.exists() else None
    tr = TrainedRun(run, data, dict(load_checkpoint(best)["meta"]), sa, joint_variant,
                    [m for m in BASELINES if m in methods], {})
    tr.checkpoints = _checkpoint_hashes(tr)
    if lay.floors_manifest.exists():
        f = read_json(lay.floors_manifest)
        tr.floors = {"methods": list(f["params"]["methods"]), "seed": int(f["params"].get("seed", 0)), "key": f["key"]}
    return tr


def _checkpoint_hashes(tr: TrainedRun) -> dict[str, str]:
    """{name: SHA-256} of every checkpoint assess uses (mc_dropout: its config; it is the predictor)."""
    lay = tr.layout
    files = {"predictor": lay.predictor_checkpoint()}
    files.update({f"sa/{v}": lay.sa_checkpoint(v) for v in tr.sa_variants})
    if tr.joint_variant:
        files["joint"] = lay.joint_checkpoint
    for b in tr.baselines:
        home = lay.baseline(b)  # files in a sub-folder (ensemble members) are keyed "<b>/<folder>"
        files.update({b if p.parent == home else f"{b}/{p.parent.name}": p for p in REGISTRY[b].checkpoints(lay)})
    return {k: file_hash(p) for k, p in files.items()}


def trained_settings(tr: TrainedRun) -> tuple[dict, dict]:
    """-> (settings {resample: {hz (Hz), max_gap (s)}, windows: {...}, evaluate: {n_boot, seed}}, {key: source}).

    The windowing settings are those the predictor was trained on (its checkpoint's
    ``windows_meta``; graph radius (m) and hops from the checkpoint itself); max_gap from the
    run's ``tracks_2hz/manifest.json``; n_boot and seed from its ``metrics.manifest.json``.
    """
    wm, src = tr.meta["windows_meta"], {}
    ckpt = f"windows_meta of {tr.layout.predictor_checkpoint()}"
    windows = {k: wm[k] for k in WINDOW_KEYS}
    windows.update(neighbor_radius=float(tr.meta["radius"]), max_hop=int(tr.meta["max_hop"]))
    src.update({f"windows.{k}": ckpt for k in WINDOW_KEYS} | {"resample.hz": ckpt})
    resample = {"hz": float(wm.get("hz", 2.0)), "max_gap": DEFAULT_MAX_GAP}
    rman = DataLayout(tr.data).resample_manifest if tr.data else None
    if rman is not None and rman.exists():
        resample["max_gap"] = float(read_json(rman)["params"]["max_gap"])
        src["resample.max_gap"] = str(rman)
    else:
        src["resample.max_gap"] = f"default {DEFAULT_MAX_GAP} s (the run records none)"
    evaluate = {"n_boot": 200, "seed": 0}
    eman = tr.layout.metrics_manifest
    if eman.exists():
        p = read_json(eman).get("params", {})
        evaluate = {"n_boot": int(p.get("n_boot", 200)), "seed": int(p.get("seed", 0))}
        src.update({"evaluate.n_boot": str(eman), "evaluate.seed": str(eman)})
    return {"resample": resample, "windows": windows, "evaluate": evaluate}, src


def apply_settings(settings: dict, overrides: list[str] | tuple[str, ...], sources: dict | None = None) -> dict:
    """A copy of ``settings`` with ``TABLE.KEY=VALUE`` overrides; a key the models fix is refused (ValueError)."""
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


__all__ = ["TrainedRun", "open_run", "trained_settings", "apply_settings", "DATASETS", "DATASET_DISPLAY",
           "OVERRIDABLE", "FIXED", "BASELINES", "WINDOW_KEYS"]

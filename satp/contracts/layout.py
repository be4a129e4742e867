"""The folders satp writes, as classes that own every path in them.

``OutLayout`` is a pipeline ``--out DIR`` (``satp run``, ``satp assess``),
``DataLayout`` a DATA_DIR (ingest -> resample -> windows), ``RunLayout`` a
RUN_DIR (models, caches, tables). Code asks these classes for a path instead
of joining strings, so the layout is written down once (DESIGN.md draws it)
and a reader finds every file a stage touches here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from satp.contracts.methods import DEFAULT_VARIANT, SEED_PREFIX, canonical, parse_variant, with_seed


@dataclass(frozen=True)
class DataLayout:
    """DATA_DIR: the ingested tables, the 2 Hz tracks and the windows."""

    root: Path

    def __init__(self, root: str | Path):
        object.__setattr__(self, "root", Path(root))

    @property
    def tracks(self) -> Path:
        return self.root / "tracks"

    @property
    def tracks_2hz(self) -> Path:
        return self.root / "tracks_2hz"

    @property
    def windows(self) -> Path:
        return self.root / "windows"

    @property
    def ingest_report(self) -> Path:
        return self.root / "ingest_report.json"

    @property
    def resample_manifest(self) -> Path:
        """tracks_2hz/manifest.json: the resampler's key and parameters (hz, max_gap)."""
        return self.tracks_2hz / "manifest.json"


def member_index(folder: Path) -> int:
    """k of an ensemble member's folder ``member_<k>``."""
    return int(folder.name.removeprefix("member_"))


@dataclass(frozen=True)
class RunLayout:
    """RUN_DIR: trained models, the stage-1 cache and the result tables."""

    root: Path

    def __init__(self, root: str | Path):
        object.__setattr__(self, "root", Path(root))

    # -- models ---------------------------------------------------------------------------
    @property
    def run_json(self) -> Path:
        return self.root / "run.json"

    @property
    def predictor(self) -> Path:
        return self.root / "predictor"

    def predictor_checkpoint(self, which: str = "best") -> Path:
        return self.predictor / f"{which}.pt"

    @property
    def cache(self) -> Path:
        return self.root / "cache"

    @property
    def predictor_source(self) -> Path:
        """RUN_DIR/predictor_source.json: where a stage-1 predictor that satp did not train came from
        (``satp import-predictions``, a ``module:Class`` predictor): name, source, file hash, features."""
        return self.root / "predictor_source.json"

    @property
    def predictors_root(self) -> Path:
        return self.root / "predictors"

    def imported(self, name: str) -> Path:
        """RUN_DIR/predictors/<name>/: a further predictor of this run, a run folder of its own (its
        run.json names the same DATA_DIR; cache/, predictions/, sa/, diagnostics/, metrics, calibrate)."""
        return self.predictors_root / name

    def imported_names(self) -> list[str]:
        """The names of the further predictors RUN_DIR/predictors/<name>/ holds (those with their
        predictor_source.json), sorted."""
        root = self.predictors_root
        return sorted(p.parent.name for p in root.glob(f"*/{self.predictor_source.name}")) if root.is_dir() else []

    @property
    def sa_root(self) -> Path:
        return self.root / "sa"

    def sa(self, variant: str) -> Path:
        """The folder of an SA variant's checkpoints (joint variants: RUN_DIR/joint, shared with the predictor;
        one seed's of a multi-seed joint run, ``...-joint-seed<k>``: RUN_DIR/joint-seed<k>, :meth:`joint_dir`)."""
        pv = parse_variant(variant)
        return self.joint_dir(pv["seed"]) if pv["joint"] else self.sa_root / variant

    def sa_checkpoint(self, variant: str) -> Path:
        """The best checkpoint of an SA variant (a joint variant's: RUN_DIR/joint/best.pt)."""
        return self.sa(variant) / "best.pt"

    @property
    def joint(self) -> Path:
        return self.root / "joint"

    def joint_dir(self, seed: int | None = None) -> Path:
        """RUN_DIR/joint (``seed`` None: the single-seed model), else RUN_DIR/joint-seed<k>: one seed's model of
        a multi-seed run (``[joint] seeds``; its cache inside it, its tables named ``joint__seed<k>``)."""
        return self.root / with_seed("joint", seed)

    def joint_seed_dirs(self) -> list[Path]:
        """The RUN_DIR/joint-seed<k>/ folders (the models of a multi-seed joint run), sorted by name."""
        return sorted(p for p in self.root.glob(f"joint-{SEED_PREFIX}*") if p.is_dir())

    @property
    def joint_checkpoint(self) -> Path:
        return self.joint / "best.pt"

    @property
    def joint_cache(self) -> Path:
        """RUN_DIR/joint/cache: the single-stage model's own stage-1 cache."""
        return self.joint / "cache"

    @property
    def baselines(self) -> Path:
        return self.root / "baselines"

    def baseline(self, name: str) -> Path:
        return self.baselines / canonical(name)

    def ensemble_members(self) -> list[Path]:
        """The deep ensemble's checkpoints in member order: member 0 is the stage-1 predictor
        (RUN_DIR/predictor/best.pt), members k >= 1 RUN_DIR/baselines/ensemble/member_<k>/best.pt.
        Empty until both the predictor and member 1 are trained."""
        trained = sorted((p for p in self.baseline("ensemble").glob("member_*/best.pt") if member_index(p.parent) >= 1),
                         key=lambda p: member_index(p.parent))
        pred = self.predictor_checkpoint()
        return [pred, *trained] if trained and pred.exists() else []

    # -- tables ---------------------------------------------------------------------------
    @property
    def predictions(self) -> Path:
        return self.root / "predictions"

    @property
    def diagnostics(self) -> Path:
        return self.root / "diagnostics"

    def table(self, kind: str, method: str, variant: str = DEFAULT_VARIANT) -> Path:
        """RUN_DIR/<kind>/<method>__<variant>.parquet, kind = predictions | diagnostics."""
        if kind not in ("predictions", "diagnostics"):
            raise ValueError(f"table kind {kind!r}; expected predictions or diagnostics")
        return self.root / kind / f"{method}__{variant}.parquet"

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.parquet"

    @property
    def test_sets(self) -> Path:
        """RUN_DIR/test_sets.parquet: the test set(s) of every test window (satp evaluate; satp.eval.test_sets)."""
        return self.root / "test_sets.parquet"

    @property
    def metrics_manifest(self) -> Path:
        return self.root / "metrics.manifest.json"

    @property
    def efficiency(self) -> Path:
        return self.root / "efficiency.parquet"

    @property
    def floors_manifest(self) -> Path:
        return self.root / "floors.manifest.json"

    @property
    def floors_models(self) -> Path:
        """The fitted floors' regressors the floors stage keeps (satp.stages.floors; its manifest describes it)."""
        return self.root / "floors.models.pkl"

    @property
    def replay_root(self) -> Path:
        return self.root / "replay"

    def replay(self, record: str) -> Path:
        """RUN_DIR/replay/<record>/: latency.parquet, predictions.parquet, replay.html (``satp replay``)."""
        return self.replay_root / record


@dataclass(frozen=True)
class OutLayout:
    """A pipeline ``--out DIR``: raw CSVs, DATA_DIR, RUN_DIR, the report, stage manifests and the log."""

    root: Path

    def __init__(self, root: str | Path):
        object.__setattr__(self, "root", Path(root))

    @property
    def raw(self) -> Path:
        return self.root / "raw"

    @property
    def data(self) -> Path:
        return self.root / "data"

    @property
    def run(self) -> Path:
        return self.root / "run"

    @property
    def report(self) -> Path:
        return self.root / "report"

    @property
    def manifests(self) -> Path:
        return self.root / "manifests"

    def manifest(self, step: str) -> Path:
        """manifests/<step>.json: the key (and result) of a pipeline stage or an assess step that is done."""
        return self.manifests / f"{step}.json"

    def started(self, stage: str) -> Path:
        """manifests/<stage>.started: the key of a pipeline stage begun and not finished (resumed when unchanged)."""
        return self.manifests / f"{stage}.started"

    def failed(self, stage: str) -> Path:
        """manifests/<stage>.failed: the key and error of a pipeline stage's last attempt that raised."""
        return self.manifests / f"{stage}.failed"

    @property
    def report_index(self) -> Path:
        return self.report / "index.html"

    @property
    def log(self) -> Path:
        return self.root / "run.log"

    @property
    def assess_json(self) -> Path:
        """``satp assess``'s record of its last call (its presence marks an assess folder)."""
        return self.root / "assess.json"

    @property
    def assess_log(self) -> Path:
        return self.root / "assess.log"


class OutFolders:
    """Mixin for an object with an ``out`` folder (a pipeline or assess context): its OutLayout folders."""

    out: Path

    @property
    def data(self) -> Path:
        return OutLayout(self.out).data

    @property
    def run(self) -> Path:
        return OutLayout(self.out).run

    @property
    def report(self) -> Path:
        return OutLayout(self.out).report

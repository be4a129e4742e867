"""Train-or-skip: the one skeleton a trained artifact is made or reused with.

A trainer describes its work by a manifest (:func:`satp.io.make_manifest`: input
hashes, parameters, code version -> key). :func:`train_or_skip` returns the
recorded result when ``out_dir/manifest.json`` has the same key; otherwise it
trains into the hidden sibling ``.<name>.new/`` (resumed after a kill when it
was started for the same key and training config), which replaces ``out_dir``
only when done (:func:`satp.engine.training.commit_staging`). The pipeline
decides which *stages* run (``DIR/manifests/``); this decides whether a stage's
*artifact* is made again, so a direct ``satp train ...`` call skips the same
way a pipeline run does. Under ``torchrun`` rank 0 alone decides, stages and
commits (:mod:`satp.engine.distributed`); every rank runs ``work``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from satp.engine import distributed
from satp.commit import settle
from satp.engine.training import TrainConfig, begin_staging, checkpoint_stale, commit_staging, run_root
from satp.io import manifest_matches, read_json, write_json


def train_or_skip(out_dir: Path, manifest: dict, force: bool, work: Callable[[Path], dict],
                  tcfg: TrainConfig | None = None, stale_outputs: Callable[[], list] = list,
                  stale_meta: tuple[dict, tuple[str, ...]] = ({}, ()), require: str | None = None,
                  new_outputs: Callable[[Path], dict] | None = None) -> dict:
    """Run ``work(folder)`` unless ``out_dir/manifest.json`` matches ``manifest``; record its result there.

    ``work`` trains into the staging folder it is given and returns a JSON-able result;
    ``stale_outputs()`` lists the tables made from the old model, removed when the new one
    is committed; ``new_outputs(folder)`` (rank 0) the new model's tables, ``{final path: write(staged
    path)}``, written into the same commit (:func:`satp.engine.training.commit_staging`). A staging folder left by a kill is resumed only when it was started for
    the same manifest key, the same ``tcfg`` and the same ``meta[k]`` for ``stale_meta =
    (meta, keys)``. ``require``: a file that must exist in ``out_dir`` for a skip (e.g.
    ``best.pt``). Returns the result plus ``skipped`` (bool).
    """
    decision = None
    if distributed.is_main():  # under torchrun rank 0 decides and stages; every rank trains into its folder
        settle(run_root(out_dir))  # a commit a killed writer left half done is finished before the manifest says "skip"
        if (not force and manifest_matches(out_dir / "manifest.json", manifest)
                and (require is None or (out_dir / require).exists())):
            decision = {**read_json(out_dir / "manifest.json").get("result", {}), "skipped": True}
        else:
            decision = str(_stage(out_dir, manifest, force, tcfg, stale_meta))
    decision = distributed.broadcast(decision)
    if isinstance(decision, dict):
        return decision
    stage = Path(decision)
    result = work(stage)
    distributed.barrier()  # every rank is done reading the staging folder (work may load its best.pt) before it moves
    if distributed.is_main():
        write_json(stage / "manifest.json", {**manifest, "result": result})
        (stage / "pending.json").unlink()
        commit_staging(stage, out_dir, stale_outputs(), new_outputs(stage) if new_outputs else None)
    distributed.barrier()
    return {**result, "skipped": False}


def _stage(out_dir: Path, manifest: dict, force: bool, tcfg: TrainConfig | None,
           stale_meta: tuple[dict, tuple[str, ...]]) -> Path:
    """The staging folder to train ``manifest``'s artifact in (a matching one left by a kill is resumed)."""

    def stale(d: Path) -> bool:
        pending = d / "pending.json"
        if pending.exists() and read_json(pending).get("key") != manifest["key"]:
            return True
        return tcfg is not None and checkpoint_stale(d, tcfg, *stale_meta)

    stage = begin_staging(out_dir, force, stale)
    write_json(stage / "pending.json", {"key": manifest["key"]})
    return stage

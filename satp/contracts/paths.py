"""The one rule for every path an artifact records about another artifact.

A path written into a JSON file (``run.json``'s ``data_dir``, a manifest's
sources) is stored *relative to the folder of the file that records it*, in
POSIX form, so a whole ``--out`` folder can be moved or copied to another
machine and still opens. :func:`record_path` writes that form and
:func:`resolve_recorded` reads it back; no other module joins a recorded path
with anything.

Runs written before this rule (``run.json`` with ``data_dir`` as typed on the
command line, i.e. relative to the working folder of the time, plus
``data_dir_abs``) keep opening: :func:`run_data_dir` tries the absolute path,
then the old relative one from the working folder, then the folder layout of
``satp run`` (``DIR/run`` beside ``DIR/data``).
"""

from __future__ import annotations

import os
from pathlib import Path, PurePosixPath

from satp.io import read_json, write_json

__all__ = ["record_path", "resolve_recorded", "write_run_json", "run_data_dir", "RUN_JSON", "RUN_JSON_VERSION"]

RUN_JSON = "run.json"
#: 2: ``data_dir`` relative to the run folder (1: as typed, plus ``data_dir_abs``).
RUN_JSON_VERSION = 2


def record_path(path: str | os.PathLike, anchor_dir: str | os.PathLike) -> str:
    """``path`` as stored in a file that lives in ``anchor_dir``: relative to it, POSIX separators."""
    rel = os.path.relpath(os.path.abspath(path), os.path.abspath(anchor_dir))
    return PurePosixPath(Path(rel)).as_posix()


def resolve_recorded(value: str, anchor_dir: str | os.PathLike) -> Path:
    """Inverse of :func:`record_path`: the path a stored value names (absolute values kept)."""
    p = Path(value)
    return p if p.is_absolute() else Path(os.path.normpath(Path(anchor_dir) / p))


def write_run_json(run_dir: str | os.PathLike, data_dir: str | os.PathLike) -> None:
    """Record (merge into) ``RUN_DIR/run.json`` which DATA_DIR this run uses."""
    run_dir = Path(run_dir)
    path = run_dir / RUN_JSON
    cur = read_json(path) if path.exists() else {}
    cur.pop("data_dir_abs", None)
    cur.update(version=RUN_JSON_VERSION, data_dir=record_path(data_dir, run_dir))
    write_json(path, cur)


def _candidates(run_dir: Path, rec: dict) -> list[Path]:
    d = rec.get("data_dir")
    if rec.get("version", 1) >= 2:
        return [resolve_recorded(d, run_dir)] if d else []
    out = [Path(rec["data_dir_abs"])] if rec.get("data_dir_abs") else []
    if d:
        out += [Path(d), resolve_recorded(d, run_dir)]
    return out + [run_dir.parent / "data"]  # the `satp run` layout: DIR/run beside DIR/data


def run_data_dir(run_dir: str | os.PathLike, required: bool = True) -> Path | None:
    """DATA_DIR of a run from ``RUN_DIR/run.json``.

    Raises FileNotFoundError naming run.json and what it names when that data
    folder is missing (or, with ``required``, when there is no run.json);
    returns None when not ``required`` and run.json or its ``data_dir`` is absent.
    """
    run_dir = Path(run_dir)
    path = run_dir / RUN_JSON
    if not path.exists():
        if required:
            raise FileNotFoundError(f"{path}: missing; run `satp train predictor DATA_DIR --run {run_dir}` first")
        return None
    try:
        rec = read_json(path)
    except ValueError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    tried = _candidates(run_dir, rec)
    if not tried:
        if required:
            raise FileNotFoundError(f"{path}: records no data_dir")
        return None
    for p in tried:
        if p.is_dir():
            return p
    raise FileNotFoundError(f"{path}: data_dir '{rec.get('data_dir')}' does not exist "
                            f"(looked at {', '.join(str(p) for p in tried)})")

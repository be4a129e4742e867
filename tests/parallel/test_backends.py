"""The data stages give byte-identical outputs and stage hashes on every backend (satp.parallel)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import satp.io
from satp.data.ingest import IngestError, ingest_interaction, ingest_sind
from satp.data.resample import resample
from satp.data.synth import synth_interaction, synth_sind
from satp.data.windows import build_windows
from satp.parallel import check_backend, map_records

SPLITS = {"mode": "time_block", "block_s": 20.0}
#: written anew by every build (wall seconds), compared without that field
VOLATILE = {"windows/build_report.json"}


@pytest.fixture(autouse=True)
def _fixed_git_commit(monkeypatch):
    # manifests record the checkout's HEAD, which another engineer may move mid-test; it is not part of the key
    monkeypatch.setattr(satp.io, "git_commit", lambda: "test")


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> Path:
    """Three small recordings: two SinD records and one INTERACTION track file."""
    root = tmp_path_factory.mktemp("raw")
    synth_sind(root / "sind", records=2, minutes=1.0, seed=5)
    synth_interaction(root / "inter", minutes=0.5, seed=3)
    return root


def _chain(raw: Path, data: Path, backend: str, workers: int) -> dict:
    kw = {"backend": backend, "workers": workers}
    return {"sind": ingest_sind(raw / "sind", data, **kw), "inter": ingest_interaction(raw / "inter", data, **kw),
            "resample": resample(data, **kw), "windows": build_windows(data, splits=SPLITS, **kw)}


def _files(data: Path) -> dict[str, bytes]:
    out = {}
    for p in sorted(data.rglob("*")):
        rel = p.relative_to(data).as_posix()
        if p.is_file() and not p.name.startswith(".satp.lock"):
            out[rel] = p.read_bytes()
    for rel in VOLATILE & out.keys():
        rep = json.loads(out[rel])
        rep.pop("seconds")
        out[rel] = json.dumps(rep, sort_keys=True).encode()
    return out


def _keys(data: Path) -> dict[str, str]:
    names = ["ingest_sind.manifest.json", "ingest_interaction.manifest.json", "tracks_2hz/manifest.json",
             "windows/manifest.json"]
    return {n: json.loads((data / n).read_text())["key"] for n in names}


@pytest.fixture(scope="module")
def serial(raw, tmp_path_factory):
    data = tmp_path_factory.mktemp("serial")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(satp.io, "git_commit", lambda: "test")
        summary = _chain(raw, data, "local", 1)
    assert summary["windows"]["n_samples"] > 0 and summary["resample"]["records"] == 3
    return data, summary


def _same_as_serial(serial, data: Path, summary: dict) -> None:
    ref, ref_summary = serial
    a, b = _files(ref), _files(data)
    assert sorted(a) == sorted(b)
    assert [k for k in a if a[k] != b[k]] == []
    assert _keys(ref) == _keys(data)
    strip = lambda s: {k: {kk: vv for kk, vv in v.items() if kk not in ("seconds", "report")}  # noqa: E731
                       for k, v in s.items()}
    assert strip(summary) == strip(ref_summary)
    assert not list(data.glob(".ingest-*")) and not (data / "windows" / ".shards").exists()


def test_local_two_workers_is_byte_identical(raw, serial, tmp_path):
    _same_as_serial(serial, tmp_path, _chain(raw, tmp_path, "local", 2))
    # unchanged inputs: every stage is skipped, whatever the backend
    again = _chain(raw, tmp_path, "local", 2)
    assert all(v["skipped"] for v in again.values())


def _broken_copy(raw: Path, dest: Path) -> Path:
    """The SinD records with record syn_2's vehicle meta lacking a required column."""
    shutil.copytree(raw / "sind", dest)
    meta = dest / "Synthetic" / "syn_2" / "Veh_tracks_meta.csv"
    lines = meta.read_text().splitlines()
    meta.write_text("\n".join(",".join(f.replace("trackId", "id") for f in ln.split(",")) if i == 0 else ln
                              for i, ln in enumerate(lines)) + "\n")
    return dest


def test_a_skipped_record_is_reported_the_same_and_strict_stops(raw, tmp_path):
    bad = _broken_copy(raw, tmp_path / "bad")
    one, two = tmp_path / "one", tmp_path / "two"
    s1 = ingest_sind(bad, one)
    s2 = ingest_sind(bad, two, backend="local", workers=2)
    assert s1["records_skipped"] == s2["records_skipped"] == ["syn_2"]
    assert _files(one) == _files(two)  # tables, report and manifest
    with pytest.raises(IngestError, match="syn_2.*missing required column") as e1:
        ingest_sind(bad, tmp_path / "s1", strict=True)
    with pytest.raises(IngestError, match="syn_2.*missing required column") as e2:
        ingest_sind(bad, tmp_path / "s2", strict=True, backend="local", workers=2)
    assert str(e1.value) == str(e2.value)
    # nothing committed, no staging folder left behind
    assert sorted(p.name for p in (tmp_path / "s2").iterdir() if not p.name.startswith(".satp.lock")) == []


def test_map_records_keeps_order_and_raises_the_first_error():
    import math

    assert map_records(math.sqrt, [9, 4, 1, 0], backend="local", workers=2) == [3.0, 2.0, 1.0, 0.0]
    assert map_records(math.sqrt, [], backend="local", workers=2) == []
    with pytest.raises(ValueError, match="math domain error"):
        map_records(math.sqrt, [1, -1, 4, -4], backend="local", workers=2)


def test_bad_backend_and_missing_extra_are_one_line_errors(monkeypatch, tmp_path):
    with pytest.raises(ValueError, match="must be one of local, dask, ray"):
        check_backend("spark")
    with pytest.raises(ValueError, match="workers = 0"):
        check_backend("local", 0)
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a))
    with pytest.raises(ValueError, match=r"pip install 'satp\[ray\]'") as e:
        resample(tmp_path, backend="ray", workers=2)
    assert "\n" not in str(e.value)


def test_importing_satp_never_imports_the_engines():
    code = ("import sys, satp.parallel, satp.data.ingest, satp.data.resample, satp.data.windows; "
            "bad = [m for m in ('dask', 'distributed', 'ray') if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def _worker_pid(_item) -> int:
    import os

    return os.getpid()


@pytest.mark.parametrize("backend", ["dask", "ray"])
def test_an_engine_is_byte_identical_and_shared_once_for_every_call_inside(backend, raw, serial, tmp_path):
    """``satp run`` wraps a pipeline in shared_engine(): one cluster / session for all its data stages; the data
    chain run on that engine (its stages find the engine already running) is byte-identical to the serial one."""
    pytest.importorskip(backend)
    if backend == "dask":
        pytest.importorskip("distributed")
    from satp.parallel import shared_engine

    with shared_engine():
        first = set(map_records(_worker_pid, range(4), backend, 2))
        second = set(map_records(_worker_pid, range(4), backend, 2))
        summary = _chain(raw, tmp_path, backend, 2)
    assert first & second  # the same worker processes served both calls
    _same_as_serial(serial, tmp_path, summary)
    apart = set(map_records(_worker_pid, range(4), backend, 2))
    assert not apart & first  # outside the block each call starts (and closes) its own

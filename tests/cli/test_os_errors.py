"""OS errors are one line naming the path and the cause, exit code 2 (issue 16, item 7).

An unreadable file, a symlink loop in an INTERACTION folder and a full disk
(``pyarrow.parquet.write_table`` raising ENOSPC partway through the windows stage of
``satp run pipeline/smoke.toml``): nothing partial is left behind, and a
rerun (after "freeing space") resumes and completes.

The ``satp`` commands are real processes: under ``setpriv`` (a root user without its file-permission override)
whole ones; the others forked from one interpreter that imported the libraries once (:mod:`tests._forkserver`).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from satp.cli import app
from satp.io import atomic_path
from satp.pipeline.runner import run_pipeline
from satp.data.synth import synth_interaction
from tests._forkserver import CLI_PRELOAD, fork_server

SCEN = "SYN_Intersection_VA"
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
_FORK: list = []


@pytest.fixture(scope="module", autouse=True)
def _fork():
    with fork_server(CLI_PRELOAD, ENV) as server:
        _FORK.append(server)
        yield server
        _FORK.remove(server)


def _satp(*args, prefix: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    if not prefix:
        return _FORK[0].run(list(args))
    return subprocess.run([*prefix, sys.executable, "-m", "satp.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=180, env=ENV)


def _error_line(res: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in res.stderr, res.stderr
    assert lines and lines[-1].startswith("error: "), res.stderr
    return lines[-1]


def _tables(data: Path) -> list[str]:
    return sorted(p.relative_to(data).as_posix() for p in data.rglob("*.parquet")) if data.exists() else []


@pytest.fixture(scope="module")
def ingested(tmp_path_factory):
    """The short smoke config (conftest's ``short_smoke_config``) run up to its ingest once -> (config text, out):
    the two tests that fail a later stage of ``satp run`` start from a copy (synth is 3.5 CPU-s)."""
    from satp.pipeline.runner import PIPELINE_DIR

    root = tmp_path_factory.mktemp("ingested")
    cfg = root / "smoke_short.toml"
    cfg.write_text((PIPELINE_DIR / "smoke.toml").read_text().replace("minutes = 1.0", "minutes = 0.2"))
    run_pipeline(cfg, root / "out", until="ingest", quiet=True)
    return cfg.read_text(), root / "out"


def _from_ingested(ingested, cfg: Path, out: Path) -> None:
    """``out``: a copy of :func:`ingested`'s run (made with the same config as ``cfg``)."""
    assert cfg.read_text() == ingested[0]
    shutil.copytree(ingested[1], out, symlinks=True)


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    r = tmp_path_factory.mktemp("raw") / "interaction"
    synth_interaction(r, minutes=0.2, seed=3)
    return r


def _no_dac_override() -> tuple[str, ...]:
    """A command prefix under which this (root) user is subject to file permissions, or skip."""
    if os.geteuid() != 0:
        return ()
    if not shutil.which("setpriv"):
        pytest.skip("running as root without setpriv: cannot make a file unreadable")
    probe = subprocess.run(["setpriv", "--bounding-set", "-dac_override,-dac_read_search", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"setpriv cannot drop capabilities here: {probe.stderr!r}")
    return ("setpriv", "--bounding-set", "-dac_override,-dac_read_search")


def test_unreadable_file_one_line_exit_2_nothing_written(raw, tmp_path):
    prefix = _no_dac_override()
    src = tmp_path / "raw"
    shutil.copytree(raw, src)
    bad = src / "recorded_trackfiles" / SCEN / "vehicle_tracks_000.csv"
    bad.chmod(0)
    try:
        data = tmp_path / "data"
        res = _satp("ingest", "interaction", src, "--out", data, prefix=prefix)
        assert res.returncode == 2
        line = _error_line(res)
        assert str(bad) in line and "Permission denied" in line
        assert _tables(data) == [] and not (data / "ingest_report.json").exists()
        # the same through `satp run`: the stage is named, nothing of it kept
        cfg = tmp_path / "cfg.toml"
        cfg.write_text(f'[ingest]\ninteraction = "{src}"\n')
        out = tmp_path / "out"
        res = _satp("run", cfg, "--out", out, "--until", "ingest", "--quiet", prefix=prefix)
        assert res.returncode == 2
        assert str(bad) in _error_line(res)
        assert "[ingest] FAILED" in res.stderr and "pipeline FAILED at stage ingest" in (out / "run.log").read_text()
        assert (out / "manifests" / "ingest.failed").exists() and _tables(out / "data") == []
    finally:
        bad.chmod(0o644)
    res = _satp("ingest", "interaction", src, "--out", tmp_path / "data")  # readable again: works
    assert res.returncode == 0, res.stderr


def test_symlink_loops_in_an_interaction_folder(raw, tmp_path):
    src = tmp_path / "raw"
    shutil.copytree(raw, src)
    rt = src / "recorded_trackfiles"
    (rt / "loop").symlink_to(".")  # a folder that contains itself
    (rt / "A").symlink_to("B")  # two links naming each other
    (rt / "B").symlink_to("A")
    (rt / SCEN / "up").symlink_to("../..")
    res = _satp("ingest", "interaction", src, "--out", tmp_path / "ok", "--json")
    assert res.returncode == 0, res.stderr  # folder loops are not followed
    assert json.loads(res.stdout)["records"] == 1
    # a track file that is a link loop: one line naming it and the cause
    looped = rt / SCEN / "vehicle_tracks_001.csv"
    looped.symlink_to("x.csv")
    (rt / SCEN / "x.csv").symlink_to("vehicle_tracks_001.csv")
    data = tmp_path / "data"
    res = _satp("ingest", "interaction", src, "--out", data)
    assert res.returncode == 2
    line = _error_line(res)
    assert str(looped) in line and "Too many levels of symbolic links" in line
    assert _tables(data) == []
    assert not [p for p in data.iterdir() if p.name.startswith(".ingest-")]


@pytest.mark.parametrize("kind", ["loop", "dangling"])
def test_a_sind_file_that_is_a_broken_link_is_fatal_as_in_interaction(tmp_path, kind):
    """One behaviour for both datasets (issue 34): a SinD input file that is a link loop (or names nothing)
    stops the ingest with one line naming it, exit 2, nothing written; it is not listed as missing."""
    from satp.data.synth import synth_sind

    src = tmp_path / "raw"
    synth_sind(src, records=1, minutes=0.1, seed=1)
    rec = next(p.parent for p in src.rglob("Veh_smoothed_tracks.csv"))
    looped = rec / "Ped_smoothed_tracks.csv"
    looped.unlink()
    if kind == "loop":
        looped.symlink_to("x.csv")
        (rec / "x.csv").symlink_to("Ped_smoothed_tracks.csv")
    else:
        looped.symlink_to("gone.csv")
    data = tmp_path / "data"
    res = _satp("ingest", "sind", src, "--out", data)
    assert res.returncode == 2, res.stdout + res.stderr
    line = _error_line(res)
    cause = "Too many levels of symbolic links" if kind == "loop" else "No such file or directory"
    assert str(looped) in line and cause in line, line
    assert _tables(data) == []


def test_disk_full_during_a_stage_of_satp_run_then_rerun_resumes(tmp_path, monkeypatch, short_smoke_config, ingested):
    """The windows stage has streamed its tensors when the disk fills up writing its index."""
    import pyarrow.parquet as pq

    out = tmp_path / "out"
    _from_ingested(ingested, short_smoke_config, out)
    real_write = pq.write_table
    calls = {"n": 0}

    def full_disk(table, where, *a, **kw):  # inside the windows stage: a few bytes, then ENOSPC
        if ".windows.tmp-" in str(where):
            calls["n"] += 1
            Path(where).write_bytes(b"PAR1")
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(table, where, *a, **kw)

    monkeypatch.setattr(pq, "write_table", full_disk)
    cfg = short_smoke_config
    res = CliRunner().invoke(app, ["run", str(cfg), "--out", str(out), "--until", "windows", "--quiet"])
    assert res.exit_code == 2, res.output
    err = res.stderr if hasattr(res, "stderr") else res.output
    lines = [ln for ln in err.splitlines() if ln.startswith("error: ")]
    assert len(lines) == 1, err
    assert "No space left on device" in lines[0] and str(out / "data" / "windows") in lines[0]
    assert "the disk is full" in lines[0]
    assert calls["n"] == 1
    # nothing partial: no windows folder, no temporary file anywhere; the failure is recorded
    assert not (out / "data" / "windows").exists()
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name]
    failed = json.loads((out / "manifests" / "windows.failed").read_text())
    assert "No space left on device" in failed["error"]
    assert "[windows] FAILED" in (out / "run.log").read_text()
    # space freed: the rerun resumes at the failed stage and completes
    monkeypatch.setattr(pq, "write_table", real_write)
    again = run_pipeline(cfg, out, until="windows", quiet=True)
    first4 = {k: again["status"][k] for k in ("synth", "ingest", "resample", "windows")}
    assert first4 == {"synth": "skipped", "ingest": "skipped", "resample": "skipped", "windows": "ran"}
    assert (out / "data" / "windows" / "features.npy").exists()
    assert not (out / "manifests" / "windows.failed").exists()


def test_failure_record_that_cannot_be_written_does_not_hide_the_error(tmp_path, monkeypatch,
                                                                    short_smoke_config, ingested):
    """On a full disk the stage's .failed file may not fit either: the stage's own error is reported."""
    import satp.pipeline.runner as P

    _from_ingested(ingested, short_smoke_config, tmp_path / "out")
    def boom(ctx):
        raise OSError(errno.ENOSPC, "No space left on device", str(ctx.data / "tracks_2hz"))

    real_write = P.write_json

    def write_json(path, obj):
        if str(path).endswith(".failed"):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real_write(path, obj)

    monkeypatch.setattr(P._BY_NAME["resample"], "run", boom)
    monkeypatch.setattr(P, "write_json", write_json)
    with pytest.raises(OSError) as e:
        run_pipeline(short_smoke_config, tmp_path / "out", until="resample", quiet=True)
    assert e.value.filename == str(tmp_path / "out" / "data" / "tracks_2hz")
    log = (tmp_path / "out" / "run.log").read_text()
    assert "[resample] FAILED" in log and "could not record the failure" in log


@pytest.mark.parametrize("exc", [
    OSError(errno.ENOSPC, "No space left on device"),
    RuntimeError("parquet: File out of specification: underlying IO error: No space left on device (os error 28)"),
])
def test_atomic_path_names_the_file_of_a_full_disk(tmp_path, exc):
    target = tmp_path / "x.bin"
    with pytest.raises(OSError) as e:
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"partial")
            raise exc
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(target)
    assert list(tmp_path.iterdir()) == []  # nothing partial


def test_torch_save_on_a_full_disk_becomes_enospc(tmp_path, monkeypatch):
    import satp.io as io

    monkeypatch.setattr(io, "_free_bytes", lambda folder: 0)
    with pytest.raises(OSError) as e:
        with atomic_path(tmp_path / "best.pt"):
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 576 vs 534")
    assert e.value.errno == errno.ENOSPC and "inline_container" in str(e.value)
    monkeypatch.setattr(io, "_free_bytes", lambda folder: 10 << 30)  # plenty of space: a real bug, left alone
    with pytest.raises(RuntimeError):
        with atomic_path(tmp_path / "best.pt"):
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 576 vs 534")


def test_cli_one_line_for_os_errors_names_the_path(tmp_path):
    from satp.cli import _one_line

    msg = _one_line(OSError(errno.ENOSPC, "No space left on device", "/x/windows"))
    assert msg.startswith("[Errno 28] No space left on device: '/x/windows'") and "the disk is full" in msg
    assert "the disk is full" in _one_line(OSError("No space left on device (polars)"))

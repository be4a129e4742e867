"""One writer per folder (issue 16, item 1), with real processes.

A first ingest is paused while it holds the data folder's lock
(``SATP_PAUSE_AT``, :mod:`satp.faults`); a second ingest of the same folder
exits 2 with one line naming the first one's pid, or waits with ``--wait``;
the first one's row accounting is intact afterwards; a lock left by a
``kill -9`` is taken over; two ``satp run`` on one ``--out`` behave the same.

Every ``satp`` (and ``python -c``) command is a real process of its own, forked from one interpreter that
imported the libraries once (:mod:`tests._forkserver`): its own pid, the one the lock records.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import threading
import time
from pathlib import Path

import polars as pl
import pytest

from satp import locks
from satp.data.ingest import ingest_sind
from satp.locks import folder_lock, read_holder
from satp.data.synth import synth_sind
from tests._forkserver import CLI_PRELOAD, Child, fork_server

#: ``satp run`` imports every stage's module (torch among them) before its first stage
PRELOAD = [*CLI_PRELOAD, "satp.cli.run", "satp.pipeline.runner", "satp.pipeline.predictors", "satp.stages.baselines",
           "satp.stages.joint", "satp.stages.imported", "satp.stages.floors", "satp.stages.cache", "satp.stages.sa",
           "satp.online.replay", "satp.eval.bench", "satp.eval.evaluate", "satp.eval.calibrate", "satp.data.resample",
           "satp.data.windows", "satp.data.synth"]
_FORK: list = []


@pytest.fixture(scope="module", autouse=True)
def _fork():
    with fork_server(PRELOAD, {**os.environ, "OMP_NUM_THREADS": "1"}) as server:
        _FORK.append(server)
        yield server
        _FORK.remove(server)


def _cli(*args) -> list[str]:
    return [str(a) for a in args]


def _run(argv: list[str], code: str | None = None):
    """``satp ARGV`` (or ``python -c CODE``) to its end as a real process -> a CompletedProcess."""
    return _FORK[0].run(argv, code=code, timeout=120)


_STARTED: list[Child] = []


@pytest.fixture(autouse=True)
def _no_leftover_processes():
    yield
    while _STARTED:
        p = _STARTED.pop()
        if p.poll() is None:
            p.kill()
            p.wait()


def _paused(cmd: list[str], flag: Path, at: str = "ingest.commit:staged") -> Child:
    """Start ``satp CMD`` and return once it is paused at ``at`` (holding its locks)."""
    proc = _FORK[0].start(cmd, env={"SATP_PAUSE_AT": at, "SATP_PAUSE_FILE": str(flag)})
    _STARTED.append(proc)
    deadline = time.time() + 180
    while not flag.exists():
        if proc.poll() is not None or time.time() > deadline:
            out, err = proc.communicate(timeout=5) if proc.poll() is not None else ("", "")
            proc.kill()
            pytest.fail(f"first process never reached {at}: rc={proc.returncode} {err[-2000:]}")
        time.sleep(0.05)
    return proc


def _accounting(data: Path, dataset: str = "sind") -> tuple[int, int, int]:
    """(records in the report, rows_written in the report, rows in the tracks table) of ``dataset``."""
    rep = json.loads((data / "ingest_report.json").read_text())
    recs = [k for k, v in rep["records"].items() if v["dataset"] == dataset and not v.get("skipped")]
    written = sum(f["rows_written"] for f in rep["files"].values()
                  if f["dataset"] == dataset and f["kind"] in ("veh_tracks", "ped_tracks"))
    rows = pl.scan_parquet(str(data / "tracks" / f"dataset={dataset}" / "**" / "*.parquet")).select(pl.len()).collect().item()
    return len(recs), written, rows


@pytest.fixture(scope="module")
def raws(tmp_path_factory):
    root = tmp_path_factory.mktemp("raws")
    big, small = root / "big", root / "small"
    synth_sind(big, records=3, minutes=0.3, seed=1)
    synth_sind(small, records=1, minutes=0.2, seed=2)
    return big, small


def test_second_ingest_exits_2_naming_the_first_and_first_stays_intact(tmp_path, raws):
    big, small = raws
    data, flag = tmp_path / "data", tmp_path / "paused"
    first = _paused(_cli("ingest", "sind", big, "--out", data, "--json"), flag)
    try:
        second = _run(_cli("ingest", "sind", small, "--out", data, "--json"))
        assert second.returncode == 2, second.stderr
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1, second.stderr
        assert lines[0].startswith(f"error: {data} is being written by pid {first.pid} (since ")
        holder = read_holder(data)
        assert holder["pid"] == first.pid and holder["host"] == socket.gethostname()
        # the second one touched nothing: the first one's staging folder is still there
        assert list(data.glob(".ingest-sind.tmp-*"))
    finally:
        flag.unlink(missing_ok=True)
    out, err = first.communicate(timeout=120)
    assert first.returncode == 0, err
    summary = json.loads(out)
    n_rec, written, rows = _accounting(data)
    assert n_rec == summary["records"] == 3
    assert written == rows > 0  # every tracks row the report counts is in the table, and no other
    assert summary["rows_read"] == summary["rows_written"] + summary["rows_rejected"]
    assert not (data / locks.INFO_NAME).exists()  # released


def test_second_ingest_with_wait_runs_after_the_first(tmp_path, raws):
    big, small = raws
    data, flag = tmp_path / "data", tmp_path / "paused"
    first = _paused(_cli("ingest", "sind", big, "--out", data, "--json"), flag)
    threading.Timer(0.6, lambda: flag.unlink(missing_ok=True)).start()
    t0 = time.time()
    res = ingest_sind(small, data, wait=120)  # blocks until the first one has finished
    assert time.time() - t0 > 0.5
    first.communicate(timeout=120)
    assert first.returncode == 0
    n_rec, written, rows = _accounting(data)
    assert n_rec == res["records"] == 1 and written == rows > 0


def test_lock_of_a_killed_process_is_taken_over(tmp_path, raws):
    big, small = raws
    data, flag = tmp_path / "data", tmp_path / "paused"
    ingest_sind(small, data)
    before = _accounting(data)
    first = _paused(_cli("ingest", "sind", big, "--out", data, "--json"), flag)
    first.send_signal(signal.SIGKILL)
    first.wait()
    flag.unlink(missing_ok=True)
    assert read_holder(data)["pid"] == first.pid  # left behind, pid no longer alive
    assert not locks.pid_alive(first.pid)
    assert _accounting(data) == before  # killed before its commit: the old state
    res = _run(_cli("ingest", "sind", big, "--out", data, "--json"))
    assert res.returncode == 0, res.stderr
    assert f"took over the lock of pid {first.pid}" in res.stderr
    n_rec, written, rows = _accounting(data)
    assert n_rec == 3 and written == rows
    assert not list(data.glob(".ingest-sind.tmp-*"))  # the killed run's staging folder was cleaned


def test_still_held_lock_of_a_dead_pid_is_broken_and_taken_over(tmp_path):
    """A lock whose recorded holder is dead although the lock is still held (a soft lock, or an
    inherited descriptor) is broken: here this test process holds it for a dead pid."""
    from filelock import FileLock

    folder = tmp_path / "d"
    folder.mkdir()
    dead = _run([], code="import os; print(os.getpid())")
    dead_pid = int(dead.stdout)
    held = FileLock(str(folder / locks.LOCK_NAME), thread_local=False)
    held.acquire(timeout=0)
    (folder / locks.INFO_NAME).write_text(json.dumps({"pid": dead_pid, "host": socket.gethostname(),
                                                      "since": "2026-01-01 00:00:00"}))
    code = ("import sys; from satp.locks import folder_lock, read_holder\n"
            f"with folder_lock({str(folder)!r}): print(read_holder({str(folder)!r})['pid'])")
    res = _run([], code=code)
    held.release()
    assert res.returncode == 0, res.stderr
    assert f"took over the lock of pid {dead_pid}" in res.stderr
    assert int(res.stdout) != dead_pid


def test_lock_is_reentrant_in_one_process_and_exclusive_across(tmp_path):
    d = tmp_path / "d"
    with folder_lock(d):
        with folder_lock(d):  # e.g. satp run holding DATA while its ingest stage takes it again
            assert read_holder(d)["pid"] == os.getpid()
        assert read_holder(d)["pid"] == os.getpid()  # still held after the inner block
        code = f"from satp.locks import folder_lock\nwith folder_lock({str(d)!r}): pass"
        res = _run([], code=code)
        assert res.returncode != 0 and "is being written by pid" in res.stderr
    assert read_holder(d) is None
    with folder_lock(d):  # free again
        pass


def test_two_pipeline_runs_on_one_out(tmp_path, short_smoke_config):
    out, flag, cfg = tmp_path / "out", tmp_path / "paused", short_smoke_config  # the smoke run's config, less data
    first = _paused(_cli("run", cfg, "--out", out, "--until", "ingest", "--quiet"), flag)
    try:
        second = _run(_cli("run", cfg, "--out", out, "--until", "synth", "--quiet"))
        assert second.returncode == 2
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error: {out} is being written by pid {first.pid} (since ")
        # a plain ingest into the run's data folder is refused too: the run holds OUT/data for its whole length
        third = _run(_cli("ingest", "sind", out / "raw" / "sind", "--out", out / "data"))
        assert third.returncode == 2 and f"{out / 'data'} is being written by pid {first.pid}" in third.stderr
    finally:
        flag.unlink(missing_ok=True)
    _, err = first.communicate(timeout=180)
    assert first.returncode == 0, err
    log = (out / "run.log").read_text()
    assert log.count("[ingest] done") == 1 and "[synth] up to date" not in log  # the second run wrote nothing

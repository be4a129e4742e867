"""One commit point for a dataset's tables and its ingest report (issue 16, item 9).

A data folder holds an INTERACTION dataset and an old SinD ingest; a new SinD
ingest is killed with a real SIGKILL (``SATP_KILL_AT``, :mod:`satp.faults`)
at each step of its commit. Afterwards (once the next writer has started,
which finishes a half-done commit) the folder is byte for byte either the
old state or the new one, tables, report and manifest together, and the next
ingest completes.

Every ``satp`` command here is a real process of its own, forked from one interpreter that imported the
libraries once (:mod:`tests._forkserver`); each step's kill is made once (:func:`killed`) and every test
that starts from it works on its own copy.
"""

from __future__ import annotations

import inspect
import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from satp.data.ingest import ingest_interaction, ingest_sind
from satp.data.ingest.stage import TABLES, journal_path, recover
from satp.io import file_hash
from satp.data.synth import synth_interaction, synth_sind
from tests._forkserver import CLI_PRELOAD, fork_server

STEPS = ["staged", "journal", *[f"table:{t}" for t in TABLES], "file:ingest_report.json",
         "file:ingest_sind.manifest.json", "done"]


def snapshot(data: Path) -> dict[str, str]:
    """Every visible file of a data folder (tables, report, manifests) with its hash."""
    return {p.relative_to(data).as_posix(): file_hash(p) for p in sorted(data.rglob("*"))
            if p.is_file() and not any(part.startswith(".") for part in p.relative_to(data).parts)}


@pytest.fixture(scope="module")
def fork():
    """The module's ``satp`` processes (:mod:`tests._forkserver`), in the environment they had as subprocesses."""
    with fork_server(CLI_PRELOAD, {**os.environ, "OMP_NUM_THREADS": "1"}) as server:
        yield server


@pytest.fixture(scope="module")
def states(tmp_path_factory):
    root = tmp_path_factory.mktemp("commit")
    inter = root / "raw_interaction"
    synth_interaction(inter, minutes=0.2, seed=3)
    # the same raw folder path in both states, so the recorded sources match; other content
    raw = {"old": root / "old_src", "new": root / "new_src"}
    synth_sind(raw["old"], records=2, minutes=0.2, seed=1)
    synth_sind(raw["new"], records=3, minutes=0.2, seed=2)
    src = root / "sind"
    folders = {}
    for name in ("old", "new"):
        if src.exists():
            shutil.rmtree(src)
        shutil.copytree(raw[name], src)
        d = root / f"data_{name}"
        ingest_interaction(inter, d)
        ingest_sind(src, d)
        folders[name] = d
    # leave src holding the new raw data: the ingest the tests kill
    return {"root": root, "src": src, "old": folders["old"], "new": folders["new"],
            "old_snap": snapshot(folders["old"]), "new_snap": snapshot(folders["new"])}


@pytest.fixture(scope="module")
def killed(states, fork, tmp_path_factory):
    """``killed(step, dest)``: what a new SinD ingest over a copy of the old state, killed at ``step`` by a real SIGKILL,
    left, copied to ``dest`` (the kill is made once per step) -> the killed process."""
    root, made = tmp_path_factory.mktemp("killed"), {}

    def at(step: str, dest: Path) -> subprocess.CompletedProcess:
        if step not in made:
            data = root / step.replace(":", "_")
            shutil.copytree(states["old"], data)
            made[step] = (fork.run(["ingest", "sind", states["src"], "--out", data],
                                   env={"SATP_KILL_AT": f"ingest.commit:{step}"}), data)
        shutil.copytree(made[step][1], dest)
        return made[step][0]

    return at


def test_the_two_states_differ_in_every_table_and_the_report(states):
    old, new = states["old_snap"], states["new_snap"]
    for t in TABLES:
        assert {k: v for k, v in old.items() if k.startswith(f"{t}/dataset=sind")} != \
               {k: v for k, v in new.items() if k.startswith(f"{t}/dataset=sind")}, t
    for f in ("ingest_report.json", "ingest_sind.manifest.json"):
        assert old[f] != new[f]
    assert {k: v for k, v in old.items() if "dataset=interaction" in k} == \
           {k: v for k, v in new.items() if "dataset=interaction" in k}


@pytest.mark.parametrize("step", STEPS)
def test_kill_at_each_commit_step_leaves_old_or_new(states, killed, step, tmp_path):
    data = tmp_path / "data"
    proc = killed(step, data)
    assert proc.returncode == -9, proc.stderr  # really killed there
    committed = step != "staged"
    assert journal_path(data, "sind").exists() == (committed and step != "done")
    if not committed:
        assert snapshot(data) == states["old_snap"]  # nothing visible changed
    recover(data)  # what the next writer (ingest, resample, build-windows) does first, under the lock
    assert snapshot(data) == (states["new_snap"] if committed else states["old_snap"])
    rep = json.loads((data / "ingest_report.json").read_text())
    n_sind = len({k for k in rep["records"] if k.startswith("sind/")})
    assert n_sind == (3 if committed else 2)
    # the next ingest completes and leaves nothing behind
    res = ingest_sind(states["src"], data)
    assert res["records"] == 3
    assert snapshot(data) == states["new_snap"]
    assert not [p.name for p in data.iterdir() if p.name.startswith(".ingest-")]


def test_next_ingest_finishes_a_half_done_commit_by_itself(states, killed, fork, tmp_path):
    """No explicit recover(): the next `satp ingest` of any dataset replays the journal first."""
    data = tmp_path / "data"
    assert killed("table:ped_meta", data).returncode == -9
    assert journal_path(data, "sind").exists()
    res = fork.run(["ingest", "interaction", states["root"] / "raw_interaction", "--out", data, "--json"])
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["skipped"] is True  # interaction unchanged
    assert snapshot(data) == states["new_snap"]


# ---------------------------------------------------------------- issue 34: readers never see half a commit
COUNT_SQL = ("SELECT count(*) AS n, count(DISTINCT record) AS records, round(sum(x), 6) AS sx FROM tracks "
             "WHERE dataset = 'sind'")


def _query(fork, data: Path, pre: str | None = None) -> subprocess.CompletedProcess:
    return fork.run(["query", data, COUNT_SQL, "--format", "json"], pre=pre)


@pytest.fixture(scope="module")
def answers(states, fork):
    """What the reader answers on the old and on the new state."""
    out = {}
    for name in ("old", "new"):
        res = _query(fork, states[name])
        assert res.returncode == 0, res.stderr
        out[name] = json.loads(res.stdout)
    assert out["old"] != out["new"]
    return out


@pytest.mark.parametrize("step", STEPS)
def test_a_reader_after_a_kill_at_each_commit_step_sees_old_or_new(states, answers, killed, fork, step, tmp_path):
    """`satp query` (a real process, as every reader: report, assess, replay) right after a kill -9 at
    each commit step, with no writer in between: it finishes the half-done commit under the lock first, so
    it answers on the new state, and the folder is then byte for byte the new one (the old one when the
    kill came before the journal)."""
    data = tmp_path / "data"
    proc = killed(step, data)
    assert proc.returncode == -9, proc.stderr
    committed = step != "staged"
    half_done = committed and step != "done"
    assert journal_path(data, "sind").exists() == half_done
    res = _query(fork, data)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout) == answers["new" if committed else "old"]
    assert ("finished the ingest commit of sind" in res.stderr) == half_done, res.stderr
    assert not journal_path(data, "sind").exists()
    assert snapshot(data) == states["new_snap" if committed else "old_snap"]


# the reader's wait for a live commit: 10 s (satp.commit.settle's default, which every reader uses); the test
# below gives its reader process a shorter one (WAIT_S) and checks that it waited that long, not 10 s of sleep
WAIT_S = 1.0
SHORT_WAIT = f"import satp.commit\nsatp.commit.settle.__defaults__ = ({WAIT_S},)"


def test_the_readers_wait_for_a_live_commit_is_10_s():
    from satp.commit import settle

    assert inspect.signature(settle).parameters["wait_s"].default == 10.0
    assert settle.__defaults__ == (10.0,)  # what SHORT_WAIT replaces


def test_a_reader_waits_for_a_live_commit_then_refuses_in_one_line(states, answers, fork, tmp_path):
    """A writer paused in the middle of its commit (holding the lock): the reader waits (10 s; ``WAIT_S`` here),
    then exits 2 with one line; once the writer finishes, the reader sees the new state."""
    data = tmp_path / "data"
    shutil.copytree(states["old"], data)
    flag = tmp_path / "pause"
    writer = fork.start(["ingest", "sind", states["src"], "--out", data],
                        env={"SATP_PAUSE_AT": "ingest.commit:table:vehicle_meta", "SATP_PAUSE_FILE": str(flag)})
    try:
        deadline = time.monotonic() + 170
        while not flag.exists():
            assert writer.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
        t0 = time.monotonic()
        res = _query(fork, data, pre=SHORT_WAIT)
        assert time.monotonic() - t0 >= WAIT_S  # it waited for the commit before it gave up
        assert res.returncode == 2, res.stderr
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert lines[-1].startswith("error: ") and "is committing an ingest" in lines[-1], res.stderr
        assert "Traceback" not in res.stderr
    finally:
        flag.unlink(missing_ok=True)
        writer.communicate(timeout=180)
    assert writer.returncode == 0
    res = _query(fork, data)
    assert res.returncode == 0 and json.loads(res.stdout) == answers["new"]


def test_without_write_access_the_reader_refuses_in_one_line(states, killed, tmp_path, monkeypatch):
    """A half-done commit in a folder this process may not write: refused, saying what to run."""
    from satp import locks
    from satp.data.ingest.stage import HalfCommitted, settle

    data = tmp_path / "data"
    assert killed("table:tracks", data).returncode == -9
    assert journal_path(data, "sind").exists()

    def no_access(folder, wait=False):
        raise PermissionError(13, "Permission denied", str(folder))

    monkeypatch.setattr(locks, "folder_lock", no_access)
    with pytest.raises(HalfCommitted, match=r"the ingest of sind was killed in the middle of its commit.*"
                                            r"run `satp resample .*data`"):
        settle(data)
    assert journal_path(data, "sind").exists()  # nothing was touched

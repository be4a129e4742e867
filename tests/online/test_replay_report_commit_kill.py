"""A kill -9 at any step of the replay or the report commit never shows a reader a mix (issue 34 item 2,
:mod:`satp.commit`; the floors, cache and diagnose commits: ``tests/stages/test_run_commits_kill.py``).

- The replay (``satp replay``: ``latency.parquet``, ``predictions.parquet``, ``replay.html`` at one point)
  of the session's smoke run, over an older replay of the same record (30 frames; the new one 40). Its
  reader is the report's replay section (:func:`satp.report.build._replay_section`: the latency row and
  the animation it copies).
- The report (``satp report``: the page, its copy of each replay animation and its manifest at one point)
  of a small fake run, over the report of the same run before its replay and ``run.json`` changed. Its
  reader is whatever opens the folder after :func:`satp.commit.settle` (what every satp reader and writer
  of a folder runs first).

The commit's steps are recorded from the real write of the old state and checked against the journal a
kill of the new write at ``:journal`` leaves (no hand-written list). The writer is killed with a real
SIGKILL at every step over a copy of the old state (:mod:`tests._kill_driver`, which also runs the writer
again over a copy of what each kill left: the replay whole; the report, which reads nothing of its folder
before its commit and writes plain files after it, forked at its commit's constructor). After a kill the
reader sees the old state (a kill before the journal) or the new one, byte for byte (the replay's timings
and the report's date aside), nothing left over; after the rerun the folder is the new state.
"""

from __future__ import annotations

import io
import json
import re
import shutil
from pathlib import Path

import polars as pl
import pytest

from satp.commit import settle
from satp.io import read_json, write_json, write_parquet
from satp.online.replay import replay
from satp.report.build import _replay_section, build_report
from tests._commit_kill import (commit_steps, group, journal_steps, kill_each, reader_faults, recording_points,
                                rerun_faults, rerun_group, snapshot)
from tests._report_fake import make_fake_run

RECORD = "syn_4"
PRELOAD = ["satp.cli", "satp.online.replay", "satp.online.animate", "satp.report.build", "satp.query"]
DATE = re.compile(rb"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d")
TIMED = re.compile(r'("(?:p50|p95|p99|max)_ms"): *[-+0-9.eNaIinf]+')


def _untimed(b: bytes) -> bytes:
    """A replay table without its timings (the ``*_ms`` columns and statistics): what a rerun reproduces."""
    import pyarrow.parquet as pq

    t = pq.read_table(io.BytesIO(b))
    meta = {k.decode(): TIMED.sub(r"\1: 0", v.decode()) for k, v in (t.schema.metadata or {}).items()}
    rows = pl.from_arrow(t).drop([c for c in t.column_names if c.endswith("_ms")]).to_dicts()
    return json.dumps([rows, meta], sort_keys=True, default=str).encode()


NORMALISE = {"replay": {"latency.parquet": _untimed, "predictions.parquet": _untimed},
             "report": {"index.html": lambda b: DATE.sub(b"<date>", b)}}
FOLDER = {"replay": Path("run") / "replay" / RECORD, "report": Path("report")}  # the folder each one commits into


def _replay_argv(smoke_out: Path, frames: int) -> list[str]:
    return ["replay", str(smoke_out), str(smoke_out / "raw" / "sind" / "Synthetic" / RECORD), "--out",
            str(FOLDER["replay"]), "--max-frames", str(frames), "--threads", "1"]


def _fake_replay(run: Path, frames: int, page: str) -> None:
    """A replay folder of the fake run (the report copies its animation and shows its latency)."""
    rep = run / "replay" / "rec_1"
    rep.mkdir(parents=True, exist_ok=True)
    lat = pl.DataFrame([{"method": "sa", "variant": "concat-lstm-distance", "device": "cpu", "threads": 1,
                         "frames": frames, "agents_mean": 4.0, "p50_ms": 1.5, "p95_ms": 2.5, "p99_ms": 3.0,
                         "max_ms": 3.5}])
    write_parquet(lat.to_arrow(), rep / "latency.parquet", metadata={"predicting_steps": {"frames": frames - 2}})
    (rep / "replay.html").write_text(f"<html><body>{page}</body></html>")


def _reader(commit: str, root: Path) -> object:
    """What a reader of the committed folder sees: the report's replay section (its html and the animation it
    copies) for the replay; the settled folder for the report (its snapshot is compared by the tests)."""
    if commit == "replay":
        copies: dict[str, bytes] = {}
        return _replay_section(root / "run", copies), {k: len(v) for k, v in copies.items()}
    settle(root / FOLDER["report"])
    return None


@pytest.fixture(scope="module")
def states(smoke_out, tmp_path_factory):
    """Per commit: the old and the new state, the steps the new write passed, and what each kill and each rerun
    left (all made in one driver process)."""
    top = tmp_path_factory.mktemp("replay-report-commits")
    olds, out, groups = {}, {}, []
    # the replay: an older replay of the same record (30 frames)
    old = top / "replay" / "old"
    (old / FOLDER["replay"]).mkdir(parents=True)
    with recording_points() as seen:
        replay(smoke_out, smoke_out / "raw" / "sind" / "Synthetic" / RECORD, out_dir=old / FOLDER["replay"],
               threads=1, max_frames=30)
    olds["replay"] = (old, seen, {"argv": _replay_argv(smoke_out, 40)})
    # the report: the fake run's report; then its replay and run.json change (the new report is the writer's)
    old = top / "report" / "old"
    assert make_fake_run(old, n_samples=12, baselines=False) == old
    _fake_replay(old / "run", 40, "old animation")
    with recording_points() as seen:
        build_report(old / "run", old / FOLDER["report"])
    work = top / "report" / "changed"
    shutil.copytree(old, work)
    _fake_replay(work / "run", 60, "new animation")
    write_json(work / "run" / "run.json", {**read_json(work / "run" / "run.json"), "note": "changed"})
    olds["report"] = (work, seen, {"argv": ["report", "run", "--out", str(FOLDER["report"])]})
    for commit, (old, seen, writer) in olds.items():
        steps = commit_steps(seen, commit)
        g, cases = group(commit, old, top / commit / "kill", steps, writer)
        again = rerun_group(g, cases, whole=commit == "replay")
        groups.append(g)
        out[commit] = {"old": old, "steps": steps, "cases": cases, "again": again}
    kill_each(groups, PRELOAD)
    for commit, st in out.items():
        norm = NORMALISE[commit]
        st["old_snap"] = snapshot(st["old"] / FOLDER[commit], norm)
        # the kill after the journal is gone: the commit ran to its end, the new state
        st["new"] = st["cases"]["done"]
        st["new_snap"] = snapshot(st["new"] / FOLDER[commit], norm)
        st["old_answer"], st["new_answer"] = _reader(commit, st["old"]), _reader(commit, st["new"])
        changed = {k for k in st["new_snap"] if st["old_snap"].get(k) != st["new_snap"][k]}
        assert {f"file:{k}" for k in changed} == set(steps_of(st)) and len(changed) >= 2, (commit, changed)
    return out


def steps_of(st: dict) -> list[str]:
    """The journal's entries (between ``journal`` and ``done``)."""
    return st["steps"][2:-1]


@pytest.mark.parametrize("commit", list(FOLDER))
def test_the_fault_points_are_the_journals_entries(states, commit):
    st = states[commit]
    assert journal_steps(st["cases"]["journal"] / FOLDER[commit], commit) == st["steps"]
    assert len(steps_of(st)) >= 3 and all(s.startswith("file:") for s in steps_of(st))


@pytest.mark.parametrize("commit", list(FOLDER))
def test_a_reader_after_a_kill_at_each_step_sees_all_old_or_all_new(states, commit, capsys):
    st, bad = states[commit], []
    for step, case in st["cases"].items():
        capsys.readouterr()
        answer = _reader(commit, case)
        bad += reader_faults(step, st, answer, capsys.readouterr().err, case / FOLDER[commit], NORMALISE[commit])
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("commit", list(FOLDER))
def test_the_writer_run_again_after_a_kill_at_each_step_finishes_the_commit(states, commit):
    st, bad = states[commit], []
    for step, again in st["again"].items():
        bad += rerun_faults(step, st["new_snap"], again / FOLDER[commit], NORMALISE[commit])
    assert not bad, "\n".join(bad)

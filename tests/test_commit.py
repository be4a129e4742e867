"""Every multi-file commit is seen all old or all new (issue 34 item 2, :mod:`satp.commit`).

``satp calibrate`` (4 tables + manifest) and ``satp evaluate`` (metrics + manifest) are killed with a
real SIGKILL (``SATP_KILL_AT``, :mod:`satp.faults`) at every step of their commit; a reader (``satp query``,
a real subprocess, with no writer in between) then answers on the old or the new state, never a mix, and
the folder is byte for byte one of them; the next writer finishes. A folder swap (:func:`satp.io.swap_folder`)
killed between its steps never leaves the folder missing (exchange), or is restored (the two-rename fallback).

Every killed writer and ``satp query`` is a real process of its own, forked from one interpreter that imported
the libraries once (:mod:`tests._forkserver`).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from satp.commit import Commit, journal_path, journals, recover, settle
from satp.eval.calibrate import TABLES, calibrate
from satp.eval.evaluate import evaluate
from satp.io import file_hash
from satp.query import query
from tests._forkserver import CLI_PRELOAD, fork_server
from tests.eval.test_calibrate import make_run

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "POLARS_MAX_THREADS": "1"}
_FORK: list = []  # the module's fork server (fixture ``_fork``)


@pytest.fixture(scope="module", autouse=True)
def _fork():
    preload = [*CLI_PRELOAD, "satp.cli.calibrate", "satp.cli.evaluate", "satp.eval.calibrate", "satp.eval.evaluate",
               "numpy.random", "pyarrow.compute", "satp.io"]
    with fork_server(preload, ENV) as server:
        _FORK.append(server)
        yield server
        _FORK.remove(server)


def snapshot(run: Path) -> dict[str, str]:
    """Every visible file of a folder with its hash."""
    return {p.relative_to(run).as_posix(): file_hash(p) for p in sorted(run.rglob("*"))
            if p.is_file() and not any(part.startswith(".") for part in p.relative_to(run).parts)}


def _satp(*args: str, kill: str | None = None) -> subprocess.CompletedProcess:
    """``satp ARGS`` as a real process (environment ``ENV``; ``kill``: the fault point it dies at)."""
    return _FORK[0].run(list(args), env={"SATP_KILL_AT": kill} if kill else None)


# one query over every table the commits change: a mix of old and new answers neither state
SQL = {"calibrate": "SELECT (SELECT count(*) FROM bounds) AS b, (SELECT count(*) FROM coverage) AS c, "
                    "(SELECT count(*) FROM alarms) AS a, (SELECT count(*) FROM slices) AS s, "
                    "(SELECT round(sum(alpha), 6) FROM coverage) AS alphas, "
                    "(SELECT count(DISTINCT alpha) FROM bounds) AS balphas",
       "evaluate": "SELECT count(*) AS n, count(sas_lo) AS lo, round(sum(sas), 6) AS s, round(sum(sas_lo), 6) AS slo FROM metrics"}
# the old and the new run of each stage (the killed writer runs the new one)
ARGS = {"calibrate": (["--alphas", "0.1", "--n-boot", "0"], ["--alphas", "0.1,0.2", "--n-boot", "0"]),
        "evaluate": (["--n-boot", "0"], ["--n-boot", "3"])}
FILES = {"calibrate": [*(f"{t}.parquet" for t in TABLES), "calibrate.manifest.json"],
         "evaluate": ["metrics.parquet", "metrics.manifest.json"]}
STEPS = {s: ["staged", "journal", *(f"file:{f}" for f in FILES[s]), "done"] for s in FILES}


def _calibrate(run: Path, args: list[str]) -> None:
    calibrate(run, alphas=[float(a) for a in args[1].split(",")], n_boot=int(args[3]))


def _evaluate(run: Path, args: list[str]) -> None:
    evaluate(run, n_boot=int(args[1]))


@pytest.fixture(scope="module")
def states(tmp_path_factory):
    """Per stage: the run before (old) and after (new) it, their snapshots and the reader's answers."""
    root = tmp_path_factory.mktemp("commit")
    base = make_run(root, seed=0, n_cal=120, n_test=160, n_shift=60)
    out = {}
    for stage, write in (("calibrate", _calibrate), ("evaluate", _evaluate)):
        old_args, new_args = ARGS[stage]
        old = root / f"{stage}_old"
        shutil.copytree(base, old)
        write(old, old_args)
        new = root / f"{stage}_new"
        shutil.copytree(old, new)
        write(new, new_args)
        answers = {k: json.loads(query(d, SQL[stage], fmt="json")) for k, d in (("old", old), ("new", new))}
        assert answers["old"] != answers["new"]
        out[stage] = {"old": old, "new": new, "old_snap": snapshot(old), "new_snap": snapshot(new),
                      "answers": answers}
        assert {f for f in FILES[stage]} <= set(out[stage]["old_snap"]), stage
        assert all(out[stage]["old_snap"][f] != out[stage]["new_snap"][f] for f in FILES[stage]), stage
    return out


CASES = [(stage, step) for stage in STEPS for step in STEPS[stage]]


@pytest.mark.parametrize("stage,step", CASES, ids=[f"{a}.commit:{b}" for a, b in CASES])
def test_a_reader_after_a_kill_at_each_commit_step_sees_old_or_new(states, stage, step, tmp_path, capsys):
    """Kill -9 (a real subprocess) at ``<stage>.commit:<step>``; the reader (`satp query`) finishes a half-done commit
    under the lock first and answers on the new state (the old one when the kill came before the journal);
    the folder is then byte for byte that state, and the next writer finds nothing left to do."""
    st = states[stage]
    run = tmp_path / "run"
    shutil.copytree(st["old"], run)
    proc = _satp(stage, str(run), *ARGS[stage][1], kill=f"{stage}.commit:{step}")
    assert proc.returncode == -9, proc.stderr  # really killed there
    committed = step != "staged"
    half_done = committed and step != "done"
    assert journal_path(run, stage).exists() == half_done
    if not committed:
        assert snapshot(run) == st["old_snap"]  # nothing visible changed
    if step == "journal":  # `satp query` itself once per stage (the CLI path); else the same reader in process
        res = _satp("query", str(run), SQL[stage], "--format", "json")
        assert res.returncode == 0, res.stderr
        answer, said = json.loads(res.stdout), res.stderr
    else:
        answer, said = json.loads(query(run, SQL[stage], fmt="json")), capsys.readouterr().err
    assert answer == st["answers"]["new" if committed else "old"]
    assert (f"finished the {stage} commit" in said) == half_done, said
    assert not journals(run)
    assert snapshot(run) == st["new_snap" if committed else "old_snap"]
    (_calibrate if stage == "calibrate" else _evaluate)(run, ARGS[stage][1])  # the next writer completes
    assert snapshot(run) == st["new_snap"]
    assert not [p.name for p in run.iterdir() if ".tmp-" in p.name]  # a dead writer's staging folder is gone


def test_the_next_writer_finishes_a_half_done_commit_by_itself(states, tmp_path, capsys):
    """No reader in between: the next `calibrate` finds the journal, finishes it under the lock, then sees its
    manifest match (the killed run's parameters) and skips."""
    run = tmp_path / "run"
    shutil.copytree(states["calibrate"]["old"], run)
    assert _satp("calibrate", str(run), *ARGS["calibrate"][1],
                 kill="calibrate.commit:file:alarms.parquet").returncode == -9
    assert journal_path(run, "calibrate").exists()
    capsys.readouterr()
    res = calibrate(run, alphas=[0.1, 0.2], n_boot=0)
    assert "finished the calibrate commit" in capsys.readouterr().err
    assert res["skipped"] is True and snapshot(run) == states["calibrate"]["new_snap"] and not journals(run)


def test_without_write_access_a_reader_refuses_in_one_line(states, tmp_path, monkeypatch):
    """A half-done calibrate commit in a folder this process may not write: refused, saying what to run."""
    from satp import locks
    from satp.commit import HalfCommitted

    run = tmp_path / "run"
    shutil.copytree(states["calibrate"]["old"], run)
    assert _satp("calibrate", str(run), *ARGS["calibrate"][1],
                 kill="calibrate.commit:file:coverage.parquet").returncode == -9

    def no_access(folder, wait=False):
        raise PermissionError(13, "Permission denied", str(folder))

    monkeypatch.setattr(locks, "folder_lock", no_access)
    with pytest.raises(HalfCommitted, match=r"the calibrate was killed in the middle of its commit.*"
                                            r"run `satp calibrate .*run` \(or any writer"):
        settle(run)
    assert journal_path(run, "calibrate").exists()  # nothing was touched


# ---------------------------------------------------------------- the replay, in process
def test_replay_is_repeatable_at_every_entry(tmp_path):
    """A journal replayed twice (a crash during the first replay) ends in the same state: files replaced,
    a folder exchanged (never missing), an entry removed, a folder adopted from outside the stage."""
    d = tmp_path / "d"
    (d / "tab").mkdir(parents=True)
    (d / "tab" / "x").write_text("old x")
    (d / "a.json").write_text("old a")
    (d / "gone").write_text("old")
    (d / ".m.new").mkdir()
    (d / ".m.new" / "w").write_text("new model")
    c = Commit(d, "t")
    c.path("tab").mkdir()
    (c.path("tab") / "x").write_text("new x")
    c.path("a.json").write_text("new a")
    c.remove("gone")
    c.adopt("m", d / ".m.new")
    # commit, but stop after the journal: then replay it twice by hand
    import satp.commit as cm

    real = cm.replay
    cm.replay = lambda folder, j: None
    try:
        c.commit()
    finally:
        cm.replay = real
    j = journal_path(d, "t")
    assert j.exists()
    saved = j.read_text()
    cm.replay(d, j)
    j.write_text(saved)  # as if the process died just before removing the journal
    assert recover(d) == ["t"]
    assert (d / "tab" / "x").read_text() == "new x" and (d / "a.json").read_text() == "new a"
    assert not (d / "gone").exists() and (d / "m" / "w").read_text() == "new model"
    assert not (d / ".m.new").exists() and not list(d.glob(".t.tmp-*")) and not journals(d)


# ---------------------------------------------------------------- a folder swap is never missing
SWAP = """
import sys
from pathlib import Path
import satp.io as io
if sys.argv[2] == "fallback":
    io._EXCHANGE = lambda a, b: False
dest = Path(sys.argv[1])
with io.atomic_path(dest) as tmp:
    tmp.mkdir()
    (tmp / "v").write_text("new")
"""


@pytest.mark.parametrize("mode,point", [("exchange", "io.swap:exchanged"), ("fallback", "io.swap:aside")])
def test_a_folder_swap_killed_in_the_middle_leaves_the_folder(tmp_path, mode, point):
    """atomic_path over an existing folder, killed between the steps of the swap: with RENAME_EXCHANGE the
    folder is there with the new content; with the two-rename fallback the next atomic_path (or a commit's
    recovery) puts the old folder back before anything else."""
    from satp.io import atomic_path, restore_swapped

    dest = tmp_path / "windows"
    dest.mkdir()
    (dest / "v").write_text("old")
    proc = _FORK[0].run([str(dest), mode], code=SWAP, env={"SATP_KILL_AT": point}, timeout=60)  # python -c SWAP
    assert proc.returncode == -9, proc.stderr
    if mode == "exchange":
        assert (dest / "v").read_text() == "new"  # never missing: exchanged in one step
        return
    assert not dest.exists() and list(tmp_path.glob(".windows.swap-*"))  # the window the fallback has
    assert restore_swapped(dest) and (dest / "v").read_text() == "old"
    with atomic_path(dest) as tmp:  # and the next writer swaps as usual
        tmp.mkdir()
        (tmp / "v").write_text("newer")
    assert (dest / "v").read_text() == "newer" and not list(tmp_path.glob(".windows.swap-*"))

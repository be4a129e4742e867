"""A kill -9 at any step of the floors, stage-1 cache or baseline diagnose commit never shows a reader a mix
(issue 34 item 2, :mod:`satp.commit`; the replay and report commits:
``tests/online/test_replay_report_commit_kill.py``).

Per commit, the tiny run holds an older committed version of the same outputs (floors of seed 0; the cache
of the predictor before a retraining; ``mu``'s tables of the test split only). The real writer
(``run_floors``; ``satp cache``; ``satp diagnose --method mu``) makes the new version, and its fault points
are recorded there, and read back from the journal a kill at ``:journal`` leaves (no hand-written list:
a new entry gets its kill). At every point the writer is killed with a real SIGKILL over a copy of the old
state (:mod:`tests._kill_driver`). Two copies of what it leaves:

- the reader first (``satp query``'s views, and for the cache the loader the next stages use): it answers
  on the old state (a kill before the journal) or the new one, and the folder is then byte for byte that
  state, with no journal or staging folder left;
- the writer run again first (what a ``satp run`` resume does): the folder is byte for byte the new state,
  nothing left over, and the reader answers on it.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from satp.contracts.cache_store import CacheStore
from satp.io import read_json, read_parquet_metadata
from satp.query import query
from satp.stages.baselines import diagnose, train_baseline
from satp.stages.cache import build_cache
from satp.stages.floors import run_floors
from satp.stages.predictor import train_predictor
from tests._commit_kill import (CLEAN_ENV, ROOT, commit_steps, group, journal_steps, kill_each, reader_faults,
                                recording_points, rerun_faults, snapshot)
from tests.conftest import TINY_GRIP

# one query over every table each commit changes: a mix of old and new tables answers neither state
SQL = {
    "floors": "SELECT method, count(*) AS n, round(sum(est), 6) AS est FROM diagnostics GROUP BY method "
              "ORDER BY method",
    "cache": "SELECT method, count(*) AS n, round(sum(pred_x), 6) AS x FROM predictions GROUP BY method "
             "ORDER BY method",
    "diagnose": "SELECT 'p:' || method AS m, count(*) AS n, round(sum(pred_x), 6) AS v FROM predictions "
                "WHERE method = 'mu' GROUP BY method UNION ALL SELECT 'd:' || method, count(*), round(sum(est), 6) "
                "FROM diagnostics WHERE method LIKE 'mu_%' GROUP BY method ORDER BY m",
}
JOURNAL = {"floors": "floors", "cache": "cache", "diagnose": "diagnose-mu-default"}
# the floors of the tiniest config (the smoke run's)
FLOORS = tomllib.loads((ROOT / "pipeline" / "smoke.toml").read_text())["floors"]["methods"]
# the killed writer (run in the case's root: run/ and data/) and the same write in process
WRITER = {
    "floors": {"call": "satp.stages.floors:run_floors", "kwargs": {"run_dir": "run", "methods": FLOORS}},
    "cache": {"argv": ["cache", "run", "--device", "cpu", "--batch-size", "6"]},
    "diagnose": {"argv": ["diagnose", "run", "--method", "mu", "--device", "cpu", "--batch-size", "6"]},
}
# what the writers import on their way (sklearn: the fitted floor, 2 s a process otherwise)
PRELOAD = ["satp.cli", "satp.stages.floors", "satp.stages.cache", "satp.stages.baselines", "satp.stages.sa",
           "satp.query", "sklearn.ensemble", "threadpoolctl"]


def _write(commit: str, root) -> None:
    """The killed writer's write, in process, in ``root`` as the killed one ran (a manifest names paths as given)."""
    run = Path("run")
    with contextlib.chdir(root):
        _write_here(commit, run)


def _write_here(commit: str, run: Path) -> None:
    if commit == "floors":
        run_floors(run, methods=FLOORS)
    elif commit == "cache":
        build_cache(run, device="cpu", batch_size=6, quiet=True)
    else:
        diagnose(run, "mu", device="cpu", batch_size=6)


def _loader(commit: str, root) -> str | None:
    """What the next stage reads, checked to be one version: the floors' tables all of the manifest's key (-> the
    key); the cache (:class:`CacheStore`) and the predictor's predictions made by the same predictor (-> its
    hash). None for a commit without such a check."""
    run = root / "run"
    if commit == "floors":  # every table of the floors was made for the manifest beside it
        key = read_json(run / "floors.manifest.json")["key"]
        assert {read_parquet_metadata(p)["manifest_key"] for p in (run / "diagnostics").glob("floor_*")} == {key}
        return key
    if commit != "cache":
        return None
    store = CacheStore(run / "cache")
    made_by = read_json(store.path / "manifest.json")["inputs"]["predictor"]
    pred = run / "predictions" / "predictor__default.parquet"
    if pred.exists():
        assert read_parquet_metadata(pred)["predictor_checkpoint_hash"] == made_by
    return made_by


def _old_states(tiny_cached_run, top) -> dict:
    """The folder each commit starts from (its older committed outputs) -> {commit: folder being written}.

    One chain for the cache and the floors: A's cache with its predictions and floors (kept aside); predictor B
    trained (it removes the tables made from A), A's predictions put back (the cache commit's old state: A's
    committed cache commit beside predictor B); B's cache, and A's floors put back beside it (the floors
    commit's old state)."""
    chain = top / "chain"
    shutil.copytree(tiny_cached_run, chain)
    run_floors(chain / "run", methods=FLOORS)
    shutil.copytree(chain / "run", top / "of-a", ignore=shutil.ignore_patterns("predictor", "cache", ".*"))
    train_predictor(chain / "data", chain / "run", epochs=1, batch_size=6, seed=1, device="cpu", config=TINY_GRIP,
                    quiet=True)
    diag = top / "diagnose" / "work"
    shutil.copytree(tiny_cached_run, diag)
    train_baseline("mu", diag / "data", diag / "run", epochs=1, batch_size=6, device="cpu")
    diagnose(diag / "run", "mu", device="cpu", splits=("test",), batch_size=6)
    return {"cache": chain, "floors": chain, "diagnose": diag}


def _put_back(top, run, commit: str) -> None:
    """The committed outputs of A's ``commit`` (its predictor predictions; the floors' tables and manifest) back."""
    if commit == "cache":
        shutil.copy2(top / "of-a" / "predictions" / "predictor__default.parquet", run / "predictions")
    else:
        shutil.copytree(top / "of-a" / "diagnostics", run / "diagnostics", dirs_exist_ok=True)
        shutil.copy2(top / "of-a" / "floors.manifest.json", run)


@pytest.fixture(scope="module")
def states(tiny_cached_run, tmp_path_factory):
    """Per commit: the old and the new state (a whole tiny root), their snapshots and answers, the fault points
    the new write passed, and the folders each kill left (a second copy of each for the rerun)."""
    top = tmp_path_factory.mktemp("run-commits")
    work = _old_states(tiny_cached_run, top)
    out, groups = {}, []
    for commit in ("cache", "floors", "diagnose"):
        if commit in ("cache", "floors"):
            _put_back(top, work[commit] / "run", commit)
        old = top / commit / "old"
        shutil.copytree(work[commit], old, symlinks=True)
        with recording_points() as seen:
            _write(commit, work[commit])
        new = top / commit / "new"
        shutil.copytree(work[commit], new, symlinks=True)
        steps = commit_steps(seen, commit)
        st = {"old": old, "new": new, "steps": steps, "old_snap": snapshot(old / "run"),
              "new_snap": snapshot(new / "run"), "old_answer": _answer_of(commit, old),
              "new_answer": _answer_of(commit, new), "old_loader": _loader(commit, old),
              "new_loader": _loader(commit, new)}
        assert st["old_answer"] != st["new_answer"] and st["old_snap"] != st["new_snap"], commit
        changed = {k for k in st["new_snap"] if st["old_snap"].get(k) != st["new_snap"][k]}
        differ = [s for s in steps[2:-1] if any(k == s[5:] or k.startswith(s[5:] + "/") for k in changed)]
        assert len(differ) >= 2, (commit, differ)  # a mix of two entries would show (cv's table is no predictor's)
        g, st["cases"] = group(commit, old, top / commit / "kill", steps, WRITER[commit])
        groups.append(g)
        out[commit] = st
    kill_each(groups, PRELOAD)
    for st in out.values():
        for step, case in st["cases"].items():
            shutil.copytree(case, case.parent / f"{case.name}-rerun", symlinks=True)
    return out


def _answer_of(commit: str, root) -> list:
    return json.loads(query(root / "run", SQL[commit], fmt="json"))


@pytest.mark.parametrize("commit", list(SQL))
def test_the_fault_points_are_the_journals_entries(states, commit):
    """The points the writer passed are its journal's entries between ``staged``/``journal`` and ``done``."""
    st = states[commit]
    assert journal_steps(st["cases"]["journal"] / "run", JOURNAL[commit]) == st["steps"]
    assert len(st["steps"]) > 4 and all(s.startswith("file:") for s in st["steps"][2:-1])


@pytest.mark.parametrize("commit", list(SQL))
def test_a_reader_after_a_kill_at_each_step_sees_all_old_or_all_new(states, commit, capsys):
    st, bad = states[commit], []
    for step, case in st["cases"].items():
        if commit == "floors" and step == st["steps"][2]:  # once the command line itself (a clean subprocess)
            res = subprocess.run([sys.executable, "-m", "satp", "query", str(case / "run"), SQL[commit], "--format",
                                  "json"], cwd=ROOT, env=CLEAN_ENV, capture_output=True, text=True, timeout=120)
            assert res.returncode == 0, res.stderr
            answer, said = json.loads(res.stdout), res.stderr
        else:
            answer = _answer_of(commit, case)  # `satp query` settles the folder first
            said = capsys.readouterr().err
        bad += reader_faults(step, st, answer, said, case / "run")
        if _loader(commit, case) != st[f"{'old' if step == 'staged' else 'new'}_loader"]:
            bad.append(f"{step}: the cache loader does not see the {'old' if step == 'staged' else 'new'} cache")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("commit", list(SQL))
def test_the_writer_run_again_after_a_kill_at_each_step_finishes_the_commit(states, commit):
    st, bad = states[commit], []
    for step, case in st["cases"].items():
        again = case.parent / f"{case.name}-rerun"
        _write(commit, again)
        bad += rerun_faults(step, st["new_snap"], again / "run")
        if _answer_of(commit, again) != st["new_answer"] or _loader(commit, again) != st["new_loader"]:
            bad.append(f"{step}: the reader does not see the new state after the rerun")
    assert not bad, "\n".join(bad)


"""Helpers of the kill-per-fault-point tests of the commits (issue 34 item 2, :mod:`satp.commit`).

A commit's fault points are not listed by hand: :func:`recording_points` records the ones the writer passes
in a real write of the commit (``<stage>.commit:staged``, ``:journal``, one per entry of the journal,
``:done``), and :func:`journal_steps` reads them back from the journal a kill at ``:journal`` leaves, so a new
entry of a commit gets its kill test without an edit here. :func:`kill_each` then kills the real writer at
every one of them (:mod:`tests._kill_driver`: one process per point, a real SIGKILL) over copies of the
older committed state.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Callable, Iterator

from satp.commit import journal_path
from satp.io import file_hash, read_json

ROOT = Path(__file__).resolve().parents[1]
#: what the killed writers see: this checkout on the path, one thread, nothing else from the test's environment
CLEAN_ENV = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "HOME": os.environ.get("HOME", "/tmp"),
             "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "POLARS_MAX_THREADS": "1",
             "LC_ALL": "C.UTF-8", **({"TMPDIR": os.environ["TMPDIR"]} if "TMPDIR" in os.environ else {})}
RESIDUE = re.compile(r"^\..*(\.tmp-\d+-[0-9a-f]{8}|\.commit\.json|\.swap-.*)$")


def snapshot(folder: Path, normalise: dict[str, Callable[[bytes], bytes]] | None = None) -> dict[str, str]:
    """Every visible file under ``folder`` with its hash (of ``normalise[name](bytes) -> bytes`` for a file that
    carries the time it was written)."""
    out = {}
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder)
        if p.is_file() and not any(part.startswith(".") for part in rel.parts):
            fix = (normalise or {}).get(rel.as_posix())
            out[rel.as_posix()] = file_hash(p) if fix is None else hashlib.sha256(fix(p.read_bytes())).hexdigest()
    return out


def differ(snap: dict[str, str], want: dict[str, str]) -> list[str]:
    """The files in which snapshot ``snap`` is not ``want`` (missing, extra or other bytes)."""
    return sorted(k for k in set(snap) | set(want) if snap.get(k) != want.get(k))


def residue(folder: Path, staging: bool = True) -> list[str]:
    """Journals, half-done swaps and (``staging``) staging folders anywhere under ``folder``: what a finished
    commit leaves none of. A reader leaves a dead writer's staging folder that no journal names (the next
    writer removes it): ``staging=False`` for what a reader must not leave."""
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob(".*") if RESIDUE.match(p.name)
                  and (staging or ".tmp-" not in p.name))


def reader_faults(step: str, st: dict, answer: object, said: str, folder: Path,
                  normalise: dict[str, Callable[[bytes], bytes]] | None = None) -> list[str]:
    """What a reader run after a kill at ``step`` got wrong, one line a fault (none: all old or all new).

    ``st`` holds the two states' ``old_answer`` / ``new_answer`` and ``old_snap`` / ``new_snap``: before the
    journal is written (``staged``) the reader must see the old state, from the journal on the new one (the
    journal is the commit point); it must leave no journal or swap (a dead staging folder no journal names
    may stay) and say it finished the commit exactly when there was one to finish.
    """
    state = "old" if step == "staged" else "new"
    bad = []
    if answer != st[f"{state}_answer"]:
        bad.append(f"{step}: the reader saw {answer}, the {state} state is {st[f'{state}_answer']}")
    if changed := differ(snapshot(folder, normalise), st[f"{state}_snap"]):
        bad.append(f"{step}: after the reader, not the {state} state: {changed}")
    if left := residue(folder, staging=step != "staged"):
        bad.append(f"{step}: the reader left {left}")
    if ("finished the" in said) != (step not in ("staged", "done")):
        bad.append(f"{step}: the reader said {said!r}")
    return bad


def rerun_faults(step: str, new_snap: dict[str, str], folder: Path,
                 normalise: dict[str, Callable[[bytes], bytes]] | None = None) -> list[str]:
    """What the writer, run again after a kill at ``step``, left wrong in ``folder``: not the new state, residue."""
    bad = []
    if changed := differ(snapshot(folder, normalise), new_snap):
        bad.append(f"{step}: after the rerun, not the new state: {changed}")
    if left := residue(folder):
        bad.append(f"{step}: the rerun left {left}")
    return bad


@contextlib.contextmanager
def recording_points() -> Iterator[list[str]]:
    """Every fault point (:func:`satp.faults.point`) the commits of this process pass, in order."""
    import satp.commit as cm

    seen: list[str] = []
    real = cm.point

    def record(name: str) -> None:
        seen.append(name)
        real(name)

    cm.point = record
    try:
        yield seen
    finally:
        cm.point = real


def commit_steps(seen: list[str], stage: str) -> list[str]:
    """The steps of ``stage``'s commit among the recorded points (``staged``, ``journal``, ``file:...``, ``done``)."""
    steps = [n.split(":", 1)[1] for n in seen if n.startswith(f"{stage}.commit:")]
    assert steps[:2] == ["staged", "journal"] and steps[-1] == "done" and steps.count("staged") == 1, steps
    return steps


def journal_steps(folder: Path, name: str) -> list[str]:
    """The steps a commit's journal (left by a kill at ``:journal``) makes the replay pass."""
    j = read_json(journal_path(folder, name))
    return ["staged", "journal", *(e["label"] for e in j["entries"]), "done"]


def slug(step: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", step)


def kill_each(groups: list[dict], preload: list[str], timeout_s: float = 300) -> None:
    """Kill each group's writer at every one of its steps (:mod:`tests._kill_driver`: ``{"stage", "old", "work",
    "steps", "dests", "argv" | "call" + "kwargs"}``; ``work`` where the writer runs over a copy of ``old``,
    ``dests[i]`` what the kill at ``steps[i]`` left), in one driver process with a clean environment; assert
    that every writer reached its commit, every kill died by SIGKILL and every rerun ended well."""
    spec = Path(groups[0]["work"]).parent / f"kill-spec-{os.getpid()}.json"
    spec.write_text(json.dumps({"preload": preload, "groups": groups, "timeout_s": timeout_s}))
    proc = subprocess.run([sys.executable, "-m", "tests._kill_driver", str(spec)], cwd=ROOT, env=CLEAN_ENV,
                          capture_output=True, text=True, timeout=timeout_s + 60)
    spec.unlink()
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    bad = [f"{w['stage']} writer: rc {w['rc']}\n{w['log']}" for w in res["writers"] if w["rc"] != 0]
    bad += [f"{r['kill']}: rc {r['rc']}\n{r['log']}" for r in res["kills"] if r["rc"] != -9]
    bad += [f"{r['kill']}: rc {r['rc']}\n{r['log']}" for r in res["reruns"] if r["rc"] != 0]
    assert not bad, "not killed at the fault point, or a rerun failed:\n" + "\n".join(bad)
    assert [r["kill"] for r in res["kills"]] == [f"{g['stage']}.commit:{s}" for g in groups for s in g["steps"]]
    assert len(res["reruns"]) == sum(len(g.get("reruns", ())) + len(g.get("reruns_whole", ())) for g in groups)


def group(stage: str, old: Path, root: Path, steps: list[str], writer: dict) -> tuple[dict, dict[str, Path]]:
    """The driver's group killing ``stage``'s writer over a copy of ``old`` at each of ``steps``, and where
    each kill's folder will be (``root/<step>``)."""
    root.mkdir(parents=True, exist_ok=True)
    dests = {step: root / slug(step) for step in steps}
    return {"stage": stage, "old": str(old), "work": str(root / "work"), "steps": steps,
            "dests": [str(dests[s]) for s in steps], **writer}, dests


def rerun_group(g: dict, cases: dict[str, Path], whole: bool) -> dict[str, Path]:
    """Add the driver's reruns to group ``g``: per step, the folder the writer run again over a copy of what the
    kill left ends in (``<step>-rerun``). ``whole``: the whole writer in a fresh child; else forked at the
    commit's constructor (:mod:`tests._kill_driver` step 3: a writer that reads nothing of its folder before
    its commit and writes plain files after it)."""
    again = {step: case.with_name(f"{case.name}-rerun") for step, case in cases.items()}
    g["reruns_whole" if whole else "reruns"] = [str(p) for p in again.values()]
    return again

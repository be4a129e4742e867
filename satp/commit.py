"""One commit point for a stage that replaces several files or folders of one folder at once.

Every stage that commits more than one file goes through :class:`Commit` (the
ingest, :mod:`satp.data.ingest.stage`; calibrate; evaluate; the floors; the
stage-1 cache; the predictions / diagnostics of a method; a trained model's
folder with the tables made from the old one; the report; a replay), so a
reader sees all of a commit or none of it:

1. The writer stages every new file or folder under a hidden staging folder
   ``FOLDER/.<name>.tmp-<pid>-<hex>/`` at the path it will have in ``FOLDER``
   (:meth:`Commit.path`), and names what goes (:meth:`Commit.remove`).
2. :meth:`Commit.commit`, under the folder's lock (:mod:`satp.locks`), writes the
   journal ``FOLDER/.<name>.commit.json`` (one atomic rename: **the commit point**)
   naming every entry with the inode of its new version, then replays it
   (:func:`replay`): each file replaces its old one (``os.replace``), each folder is
   exchanged with its old one (:func:`satp.io.swap_folder`: never missing), each
   removed entry goes to the staging folder's trash; then the journal is removed.
   Every step can be repeated: an entry whose destination already has the recorded
   inode is done.
3. A kill -9 before the journal exists changes nothing visible (the staging folder of
   a dead process is removed by the next :func:`recover`); after it, the journal is
   replayed to the end by :func:`recover`, which every writer of the folder runs first
   (:class:`Commit` itself, :func:`satp.data.lock.data_folder`) and every reader through
   :func:`settle`.

Readers take no lock. ``satp query``, ``satp report``, ``satp assess``, the online
predictor and ``satp replay`` call :func:`settle` on the folders they read: a journal that
no live process holds is replayed there, under the lock; a live writer's commit (a few
renames) is waited for (10 s); where neither is possible the reader refuses with one line
(:class:`HalfCommitted`, exit code 2) saying what to run. ``satp query`` also re-runs a
query that a commit overlapped (:func:`consistent_read`, comparing :func:`generation`).

Fault points (:func:`satp.faults.point`) at every step: ``<stage>.commit:staged`` (before
the journal), ``<stage>.commit:journal`` (just after the commit point), one per entry
(``<stage>.commit:<label>``, default ``file:<path>``) and ``<stage>.commit:done`` (journal
removed). Tested with real subprocesses killed at each of them in
``tests/test_commit.py`` (calibrate, evaluate, a folder swap) and
``tests/data/test_ingest_commit.py`` (ingest).
"""

from __future__ import annotations

import os
import re
import shutil
import time
import uuid
from pathlib import Path
from typing import Any, Callable, Iterable

from satp.faults import point
from satp.io import glob_escape, read_json, restore_swapped, restore_swapped_in, swap_folder, write_json

JOURNAL_GLOB = ".*.commit.json"
_STAGE_RE = re.compile(r"^\.(?P<name>.+)\.tmp-(?P<pid>\d+)-[0-9a-f]{8}$")
TRASH = ".trash"


class HalfCommitted(OSError):
    """A folder holds a commit that is not finished and cannot be finished now (exit code 2)."""


def journal_path(folder: str | os.PathLike, name: str) -> Path:
    """The journal of commit ``name`` in ``folder`` (``.<name>.commit.json``)."""
    return Path(folder) / f".{name}.commit.json"


def journals(folder: str | os.PathLike) -> list[Path]:
    """The commit journals in ``folder``: commits that began and have not ended."""
    d = Path(folder)
    return sorted(d.glob(JOURNAL_GLOB)) if d.is_dir() else []


def _ino(p: Path) -> int | None:
    try:
        return p.lstat().st_ino
    except FileNotFoundError:
        return None


def _discard(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        p.unlink(missing_ok=True)


class Commit:
    """The staged new state of several entries of ``folder``, made current at one point.

    ``name``: the journal's name (``.<name>.commit.json``; one commit per name at a time);
    ``stage``: the stage's name in messages and fault points (``<stage>.commit:<step>``);
    ``of``: what it is about, for messages (``ingest of sind``); ``hint``: the command that
    finishes it (``{folder}`` is replaced by the folder), for :class:`HalfCommitted`.
    Use as a context manager: an exception before :meth:`commit` drops the stage.
    """

    def __init__(self, folder: str | os.PathLike, name: str, stage: str | None = None, of: str | None = None,
                 hint: str | None = None, root: Path | None = None):
        self.folder = Path(folder)
        self.name = name
        self.stage = stage or name
        self.of = of
        self.hint = hint
        self.folder.mkdir(parents=True, exist_ok=True)
        if root is None:
            settle(self.folder)  # a commit a killed writer left half done is finished first
            _drop_dead_stages(self.folder, name)
        self.root = root or self.folder / f".{name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.entries: dict[str, dict[str, Any]] = {}
        self.done = False

    def path(self, rel: str | os.PathLike, label: str | None = None) -> Path:
        """The staged path of ``FOLDER/rel`` (parents created): write the new file or folder there."""
        rel = Path(rel).as_posix()
        self.entries[rel] = {"path": rel, "new": True, "label": label or f"file:{rel}"}
        p = self.root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def adopt(self, rel: str | os.PathLike, staged: str | os.PathLike, label: str | None = None) -> None:
        """``staged`` (a file or folder inside ``folder``, outside the staging folder: e.g. a training's
        resumable ``.<name>.new/``) becomes ``FOLDER/rel`` at the commit."""
        rel = Path(rel).as_posix()
        src = Path(os.path.relpath(Path(staged), self.folder)).as_posix()
        self.entries[rel] = {"path": rel, "src": src, "new": True, "label": label or f"file:{rel}"}

    def remove(self, rel: str | os.PathLike, label: str | None = None) -> None:
        """``FOLDER/rel`` goes at the commit (if it exists)."""
        rel = Path(rel).as_posix()
        self.entries[rel] = {"path": rel, "new": False, "label": label or f"file:{rel}"}

    def commit(self, wait: bool | float = 600) -> None:
        """Make every staged entry current at one point (module docstring). Raises only before the journal
        exists (nothing changed) or during the replay (the journal stays; the next :func:`recover` ends it)."""
        from satp.locks import folder_lock

        point(f"{self.stage}.commit:staged")
        entries = []
        for e in self.entries.values():
            staged = self.folder / e["src"] if "src" in e else self.root / e["path"]
            if e["new"] and _ino(staged) is None:
                raise FileNotFoundError(2, f"{self.stage}: nothing was staged for {e['path']}", str(staged))
            entries.append({**e, "ino": _ino(staged) if e["new"] else None})
        self.root.mkdir(parents=True, exist_ok=True)
        with folder_lock(self.folder, wait=wait):
            jpath = journal_path(self.folder, self.name)
            write_json(jpath, {"version": 2, "name": self.name, "stage": self.stage, "of": self.of,
                               "hint": self.hint, "root": self.root.name, "entries": entries})
            point(f"{self.stage}.commit:journal")
            replay(self.folder, jpath)
        self.done = True

    def abort(self) -> None:
        """Drop the stage, unless it is committed (its journal names it: :func:`recover` finishes it)."""
        j = journal_path(self.folder, self.name)
        try:
            if j.exists() and read_json(j).get("root") == self.root.name:
                return
        except (OSError, ValueError):
            pass
        shutil.rmtree(self.root, ignore_errors=True)

    def __enter__(self) -> Commit:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None or not self.done:
            self.abort()


def commit_files(folder: str | os.PathLike, name: str, writers: dict[str, Callable[[Path], Any]],
                 remove: Iterable[str] = (), **kw) -> dict[str, Any]:
    """Stage ``writers`` (``rel path -> write(staged_path)``), drop ``remove``, commit at one point.
    Returns each writer's result. ``kw``: :class:`Commit`'s ``stage``, ``of``, ``hint``."""
    with Commit(folder, name, **kw) as c:
        out = {rel: write(c.path(rel)) for rel, write in writers.items()}
        for rel in remove:
            c.remove(rel)
        c.commit()
    return out


def _v1_entries(j: dict) -> tuple[list[dict], str]:
    """A version-1 (ingest-only) journal's tables and files as entries."""
    ds = j["dataset"]
    entries = [{"path": f"{t}/dataset={ds}", "new": bool(has), "ino": None, "label": f"table:{t}", "v1": True}
               for t, has in j["tables"].items()]
    entries += [{"path": f"files/{n}", "dest": n, "new": True, "ino": None, "label": f"file:{n}", "v1": True}
                for n in j["files"]]
    return entries, j["stage"]


def replay(folder: str | os.PathLike, jpath: str | os.PathLike) -> str:
    """Carry out a commit journal to the end; every step can be repeated after a crash. Returns its name."""
    folder, jpath = Path(folder), Path(jpath)
    j = read_json(jpath)
    if j.get("version", 1) == 1:
        entries, root_name = _v1_entries(j)
        stage, name = "ingest", f"ingest-{j['dataset']}"
    else:
        entries, root_name, stage, name = j["entries"], j["root"], j["stage"], j["name"]
    root = folder / root_name
    trash = root / TRASH
    for e in entries:
        dest = folder / e.get("dest", e["path"])
        new = folder / e["src"] if "src" in e else root / e["path"]
        restore_swapped(dest)  # a two-rename swap (no RENAME_EXCHANGE) killed half way
        if not e["new"] or e.get("v1"):
            if e["new"] and not new.exists():
                point(f"{stage}.commit:{e['label']}")
                continue  # a v1 entry swapped in before the crash
            if dest.exists() or dest.is_symlink():
                if not e["new"] or dest.is_dir() and not dest.is_symlink():
                    trash.mkdir(parents=True, exist_ok=True)
                    dest.rename(trash / f"{dest.name}-{uuid.uuid4().hex[:8]}")
            if e["new"]:
                dest.parent.mkdir(parents=True, exist_ok=True)
                os.replace(new, dest)
        elif _ino(dest) == e["ino"]:
            if new.exists() or new.is_symlink():
                _discard(new)  # the old folder, where an exchange left it
        elif new.exists() or new.is_symlink():
            dest.parent.mkdir(parents=True, exist_ok=True)
            if new.is_dir() and not new.is_symlink() and dest.is_dir() and not dest.is_symlink():
                old = swap_folder(new, dest)
                trash.mkdir(parents=True, exist_ok=True)
                old.rename(trash / f"{dest.name}-{uuid.uuid4().hex[:8]}")
            else:
                if dest.is_dir() and not dest.is_symlink():
                    trash.mkdir(parents=True, exist_ok=True)
                    dest.rename(trash / f"{dest.name}-{uuid.uuid4().hex[:8]}")
                os.replace(new, dest)
        point(f"{stage}.commit:{e['label']}")
    shutil.rmtree(root, ignore_errors=True)  # before the journal goes: a replay needs none of it now
    jpath.unlink()
    point(f"{stage}.commit:done")
    return name


def recover(folder: str | os.PathLike) -> list[str]:
    """Finish every commit a killed process left half done in ``folder`` (replay its journal), restore a
    folder a killed two-rename swap left aside (:func:`satp.io.restore_swapped_in`), and remove the staging
    folders of dead processes; return the names of the commits finished.

    Call it holding the folder's lock (:func:`satp.locks.folder_lock`).
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    restore_swapped_in(folder)
    done = [replay(folder, j) for j in journals(folder)]
    _drop_dead_stages(folder)
    return done


def _drop_dead_stages(folder: Path, name: str | None = None) -> None:
    """Remove the staging folders (of commit ``name``, or of every commit) whose process is gone: a kill
    before the commit point left them (no journal names them; a live writer's are kept)."""
    from satp.locks import pid_alive

    for p in folder.glob(f".{glob_escape(name)}.tmp-*" if name else ".*.tmp-*"):
        m = _STAGE_RE.match(p.name)
        if m and p.is_dir() and not pid_alive(int(m["pid"])) and not any(
                _journal_root(j) == p.name for j in journals(folder)):
            shutil.rmtree(p, ignore_errors=True)


def _journal_root(j: Path) -> str | None:
    try:
        d = read_json(j)
    except (OSError, ValueError):
        return None
    return d.get("root", d.get("stage"))


def _describe(j: Path) -> tuple[str, str, str | None]:
    """(``ingest commit of sind``, ``ingest of sind``, hint) of a journal, for messages."""
    try:
        d = read_json(j)
    except (OSError, ValueError):
        return "commit", "commit", None
    if d.get("version", 1) == 1:
        return f"ingest commit of {d.get('dataset')}", f"ingest of {d.get('dataset')}", "satp resample {folder}"
    of = f" of {d['of']}" if d.get("of") else ""
    return f"{d['stage']} commit{of}", f"{d['stage']}{of}", d.get("hint")


def settle(folder: str | os.PathLike, wait_s: float = 10.0) -> list[str]:
    """Make ``folder`` readable as one state before a reader reads it (module docstring).

    Nothing to do without a journal. A journal that no live process holds is finished here, under the
    folder's lock (:func:`recover`; the terminal says so). A live writer's commit is waited for, at most
    ``wait_s`` seconds. Raises :class:`HalfCommitted` (one line: what to run) when the commit can be
    finished neither way (no write access, or the writer takes longer). Returns the commits finished here.
    """
    from satp.console import say
    from satp import locks

    folder = Path(folder)
    deadline = time.monotonic() + wait_s
    while journals(folder):
        holder = locks.holder_if_locked(folder)
        if holder is None:
            described = [_describe(j) for j in journals(folder)]
            try:
                with locks.folder_lock(folder, wait=False):
                    done = recover(folder)
            except locks.FolderBusy:
                continue  # a writer took it a moment ago: wait for its commit as below
            except PermissionError as e:
                what = ", ".join(d[1] for d in described)
                hints = [d[2].replace("{folder}", str(folder)) for d in described if d[2]]
                run = f"run `{hints[0]}` (or any writer of the folder)" if hints else "run any writer of the folder"
                raise HalfCommitted(
                    f"{folder}: the {what} was killed in the middle of its commit, so its files are half old, "
                    f"half new, and this process may not finish it ({e.strerror}); with write access, {run}, "
                    "which finishes the commit first") from None
            if done:
                say(f"note: {folder}: finished the {', '.join(d[0] for d in described)} that a killed process "
                    "left half done (its files were half old, half new)")
            return done
        if time.monotonic() > deadline:
            what = ", ".join(_describe(j)[1] for j in journals(folder)) or "commit"
            article = "an" if what[:1] in "aeiou" else "a"
            raise HalfCommitted(f"{folder}: pid {holder.get('pid')} is committing {article} {what} (its files are "
                                "changing); run the command again when it has finished")
        time.sleep(0.05)
    return []


def generation(folder: str | os.PathLike) -> tuple:
    """What changes at every commit into ``folder``: its journals and the identity (inode, mtime) of every
    visible entry directly in it (a replaced file or exchanged folder has a new inode; a folder whose
    entries were swapped a new mtime). Equal before and after a read: no commit ran in between."""
    d = Path(folder)
    if not d.is_dir():
        return ((), ())
    stats = []
    for p in sorted(d.iterdir()):
        if p.name.startswith("."):
            continue
        try:
            st = p.lstat()
            stats.append((p.name, st.st_ino, st.st_mtime_ns))
        except FileNotFoundError:
            stats.append((p.name, None, None))
    return tuple(j.name for j in journals(d)), tuple(stats)


def consistent_read(folders: str | os.PathLike | Iterable[str | os.PathLike | None] | None, read: Callable,
                    tries: int = 3):
    """``read()`` of ``folders`` that no commit changed in the middle (each settled first; retried when a
    commit ran meanwhile). No folders: just ``read()``."""
    if folders is None or isinstance(folders, (str, os.PathLike)):
        folders = [folders]
    folders = [Path(f) for f in folders if f is not None]
    if not folders:
        return read()
    for _ in range(tries):
        for f in folders:
            settle(f)
        before = [generation(f) for f in folders]
        out = read()
        if [generation(f) for f in folders] == before:
            return out
    raise HalfCommitted(f"{', '.join(map(str, folders))}: commits kept changing it while it was read ({tries} "
                        "tries); run it again")


__all__ = ["Commit", "commit_files", "HalfCommitted", "journal_path", "journals", "replay", "recover", "settle",
           "generation", "consistent_read"]

"""One writer per folder: a lock per data folder and per pipeline ``--out`` folder.

``with folder_lock(DIR):`` holds ``DIR/.satp.lock`` (an OS file lock, via the
``filelock`` library) for as long as the block runs and records who holds it
in ``DIR/.satp.lock.json`` (pid, host, start time, command). A second writer
of the same folder either waits (``wait=True``, or a number of seconds;
``--wait`` on the command line) or fails at once with :class:`FolderBusy`,
one line: ``DIR is being written by pid N (since <time>)`` (exit code 2 on the
command line).

- Re-entrant per process: a function that takes a folder's lock can be
  called while the same process already holds it (``satp run`` holds its out
  folder and data folder for the whole run; the ingest, resample and
  build-windows inside it take the data folder's lock again for free).
- Stale locks: the OS releases a file lock when its process dies, so a lock
  left by a ``kill -9`` is simply taken (the terminal notes that the previous
  holder, pid N, is gone). Where the lock is still held although the recorded
  holder is not alive on this host (a soft lock on a file system without
  ``flock``, or a child that inherited the descriptor), the lock file is
  broken and taken over, under a short guard lock so two newcomers cannot
  both take it.
- Readers (``satp query``, ``satp status``) take no lock.

This module is generic (any folder) and imports nothing of satp but the
console: a DATA_DIR's lock with its ingest recovery is
:func:`satp.data.lock.data_folder`.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Iterator

from filelock import FileLock, Timeout

from satp.console import say

LOCK_NAME = ".satp.lock"
INFO_NAME = ".satp.lock.json"

_held: dict[str, list] = {}  # realpath -> [FileLock, depth]: this process's locks (re-entrancy)
_guard = threading.Lock()


class FolderBusy(OSError):
    """Another process holds the folder's lock (a user error: exit code 2 on the command line)."""

    def __init__(self, folder: Path, holder: dict | None):
        self.folder = Path(folder)
        self.holder = holder
        super().__init__(describe(folder, holder) + "; wait for it to finish, or pass --wait")


def describe(folder: str | os.PathLike, holder: dict | None) -> str:
    """``DIR is being written by pid N (since <time>)`` (with the host when it is another one)."""
    if not holder or "pid" not in holder:
        return f"{folder} is being written by another process (it recorded no pid)"
    where = "" if holder.get("host") == socket.gethostname() else f" on host {holder.get('host')}"
    msg = f"{folder} is being written by pid {holder['pid']}{where} (since {holder.get('since', '?')})"
    if _stale(holder):
        msg += f"; pid {holder['pid']} is no longer running but a process it started still holds the lock"
    return msg


def read_holder(folder: str | os.PathLike) -> dict | None:
    """The holder recorded beside the folder's lock (pid, host, since, command), or None."""
    try:
        return json.loads((Path(folder) / INFO_NAME).read_text())
    except (OSError, ValueError):
        return None


def pid_alive(pid: int) -> bool:
    """True when ``pid`` is a running (not zombie) process on this host."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except (OSError, IndexError):
        return True


def _proc_start(pid: int) -> str | None:
    """The process's start time in clock ticks since boot (Linux), to tell a reused pid apart."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def _stale(holder: dict | None) -> bool:
    """The recorded holder ran on this host and is gone (or its pid now belongs to another process)."""
    if not holder or "pid" not in holder or holder.get("host") != socket.gethostname():
        return False
    pid = int(holder["pid"])
    if not pid_alive(pid):
        return True
    started = holder.get("proc_start")
    return started is not None and _proc_start(pid) not in (None, started)


def _try(lock: FileLock, timeout: float) -> bool:
    try:
        lock.acquire(timeout=timeout)
        return True
    except Timeout:
        return False


def _write_holder(folder: Path) -> None:
    info = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%d %H:%M:%S %z"),
            "proc_start": _proc_start(os.getpid()), "command": " ".join(sys.argv)[:500]}
    tmp = folder / f".{INFO_NAME}.tmp-{os.getpid()}"
    tmp.write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, folder / INFO_NAME)


def _break_stale(folder: Path, lock: FileLock, seen: dict) -> FileLock | None:
    """Take a lock whose recorded holder is dead but which is still held; None if it turns out live."""
    time.sleep(0.5)  # a holder that has just taken the lock writes its record within milliseconds
    if read_holder(folder) != seen:
        return None
    guard = FileLock(str(folder / f"{LOCK_NAME}.break"), thread_local=False)
    if not _try(guard, 10):
        return None
    try:
        if read_holder(folder) != seen:
            return None
        if _try(lock, 0):
            return lock
        (folder / LOCK_NAME).unlink(missing_ok=True)  # the old holder keeps a lock on a file nobody opens again
        fresh = FileLock(str(folder / LOCK_NAME), thread_local=False)
        if not _try(fresh, 0):
            return None
        say(f"note: {folder}: took over the lock of pid {seen.get('pid')} (since {seen.get('since')}), "
            "which is no longer running")
        _write_holder(folder)  # before the guard is released, so no second newcomer breaks this lock
        return fresh
    finally:
        guard.release()


def _acquire(folder: Path, wait: bool | float) -> FileLock:
    lock = FileLock(str(folder / LOCK_NAME), thread_local=False)
    if _try(lock, 0):
        previous = read_holder(folder)
        if previous and previous.get("pid") != os.getpid() and _stale(previous):
            say(f"note: {folder}: took over the lock of pid {previous['pid']} (since {previous.get('since')}), "
                "which is no longer running")
        _write_holder(folder)
        return lock
    holder = read_holder(folder)
    if holder is None:  # taken a moment ago: give the holder time to record itself
        time.sleep(0.2)
        holder = read_holder(folder)
    if _stale(holder) and (taken := _break_stale(folder, lock, holder)) is not None:
        return taken
    if not wait:
        raise FolderBusy(folder, holder)
    say(f"waiting: {describe(folder, holder)}")
    if not _try(lock, -1 if wait is True else float(wait)):
        raise FolderBusy(folder, read_holder(folder))
    _write_holder(folder)
    return lock


@contextlib.contextmanager
def folder_lock(folder: str | os.PathLike, wait: bool | float = False) -> Iterator[Path]:
    """Hold ``folder``'s writer lock for the block (created if missing); see the module docstring.

    ``wait``: False (default) raises :class:`FolderBusy` at once when another
    process holds it; True waits as long as it takes; a number waits that many
    seconds, then raises.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    key = os.path.realpath(folder)
    with _guard:
        mine = _held.get(key)
        if mine is not None:
            mine[1] += 1
    if mine is not None:  # this process holds it already
        try:
            yield folder
        finally:
            with _guard:
                mine[1] -= 1
        return
    lock = _acquire(folder, wait)
    with _guard:
        _held[key] = [lock, 1]
    try:
        yield folder
    finally:
        with _guard:
            _held.pop(key, None)
        try:
            (folder / INFO_NAME).unlink(missing_ok=True)
        finally:
            lock.release()


def holder_if_locked(folder: str | os.PathLike) -> dict | None:
    """Who holds ``folder``'s lock now, or None when nobody does. Side-effect free (it takes nothing, so a
    writer starting at the same moment is never refused because of it): a holder records itself beside
    the lock and removes the record on release, so a record whose process is alive (or on another host)
    is a live holder."""
    folder = Path(folder)
    if os.path.realpath(folder) in _held:
        return read_holder(folder) or {"pid": os.getpid()}
    holder = read_holder(folder)
    if holder is None or "pid" not in holder or _stale(holder):
        return None
    return holder


__all__ = ["FolderBusy", "folder_lock", "holder_if_locked", "read_holder", "describe", "pid_alive",
           "LOCK_NAME", "INFO_NAME"]

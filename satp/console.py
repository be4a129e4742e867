"""Terminal output of long work: progress bars and status lines, silenced in one place.

Library code never prints directly: it calls :func:`progress` for a bar and
:func:`say` for a status line (both on stderr, so stdout stays for results).
``with quiet():`` (what ``--quiet`` does) silences both for everything inside.
``with copy_to(sink):`` sends every status line to ``sink`` too, quiet or not:
``satp run`` copies them (epoch lines, skips, summaries) into ``DIR/run.log``,
so the log holds what the terminal showed and what ``--quiet`` kept off it
(progress bars are never logged: a bar is redrawn, not a line). Under
``torchrun`` only rank 0 talks.
"""

from __future__ import annotations

import contextlib
import os
import sys
from typing import Callable, Iterable, Iterator, TypeVar

from tqdm import tqdm

T = TypeVar("T")
_state = {"quiet": False}
_sinks: list[Callable[[str], None]] = []


@contextlib.contextmanager
def quiet(on: bool = True) -> Iterator[None]:
    """Silence :func:`progress` and :func:`say` inside the block (when ``on``)."""
    old = _state["quiet"]
    _state["quiet"] = old or on
    try:
        yield
    finally:
        _state["quiet"] = old


@contextlib.contextmanager
def copy_to(sink: Callable[[str], None]) -> Iterator[None]:
    """Inside the block, every :func:`say` line is also passed to ``sink`` (even when quiet)."""
    _sinks.append(sink)
    try:
        yield
    finally:
        _sinks.remove(sink)


def is_quiet() -> bool:
    return _state["quiet"]


def _other_rank() -> bool:
    """True in a ``torchrun`` process other than rank 0: only rank 0 talks (``RANK`` is torchrun's)."""
    return os.environ.get("RANK", "0") != "0"


def progress(iterable: Iterable[T] | None = None, desc: str = "", disable: bool | None = False, **kw) -> tqdm:
    """A tqdm bar on stderr; off when quiet or when ``disable``, and when stderr is not a terminal
    (a log file gets the :func:`say` lines, not thousands of bar redraws)."""
    return tqdm(iterable, desc=desc, disable=True if (_state["quiet"] or disable or _other_rank()) else None, file=sys.stderr, **kw)


def say(msg: str) -> None:
    """One status line on stderr, unless quiet; to every :func:`copy_to` sink either way."""
    if _other_rank():
        return
    for sink in list(_sinks):
        sink(msg)
    if not _state["quiet"]:
        print(msg, file=sys.stderr, flush=True)

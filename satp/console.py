"""Terminal output of long work: progress bars and status lines, silenced in one place.

Library code never prints directly: it calls :func:`progress` for a bar and
:func:`say` for a status line (both on stderr, so stdout stays for results).
``with quiet():`` (what ``--quiet`` does) silences both for everything inside;
the pipeline's ``run.log`` still records each stage. Under ``torchrun`` only rank 0 talks.
"""

from __future__ import annotations

import contextlib
import os
import sys
from typing import Iterable, Iterator, TypeVar

from tqdm import tqdm

T = TypeVar("T")
_state = {"quiet": False}


@contextlib.contextmanager
def quiet(on: bool = True) -> Iterator[None]:
    """Silence :func:`progress` and :func:`say` inside the block (when ``on``)."""
    old = _state["quiet"]
    _state["quiet"] = old or on
    try:
        yield
    finally:
        _state["quiet"] = old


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
    """One status line on stderr, unless quiet."""
    if not (_state["quiet"] or _other_rank()):
        print(msg, file=sys.stderr, flush=True)

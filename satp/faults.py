"""Fault points for the crash tests: make this process die or pause at a named step.

Library code calls :func:`point` at the steps whose interruption matters (every
multi-file commit, :mod:`satp.commit`: ``<stage>.commit:<step>``; a folder swap,
:func:`satp.io.swap_folder`: ``io.swap:<step>``). Nothing happens unless the
environment asks for it, so the cost in normal runs is one dictionary lookup:

- ``SATP_KILL_AT=<name>``: the process sends itself SIGKILL at the point
  ``<name>`` (as a ``kill -9`` from outside would), e.g.
  ``SATP_KILL_AT=ingest.commit:journal``.
- ``SATP_PAUSE_AT=<name>`` with ``SATP_PAUSE_FILE=<path>``: at the point the
  process creates ``<path>`` and waits (at most 10 minutes) until someone
  removes it, so a test can act while it holds a lock (the first time it
  reaches the point only).

``tests/pipeline/test_concurrency.py``, ``tests/data/test_ingest_commit.py`` and ``tests/test_commit.py`` use them
with real subprocesses.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path


def point(name: str) -> None:
    """A named step; dies or pauses here when the environment says so (see the module docstring)."""
    env = os.environ
    if env.get("SATP_KILL_AT") == name:
        os.kill(os.getpid(), signal.SIGKILL)
        time.sleep(10)  # SIGKILL is delivered at once; never returns
    if env.get("SATP_PAUSE_AT") == name and env.get("SATP_PAUSE_FILE"):
        del env["SATP_PAUSE_AT"]  # once per process
        flag = Path(env["SATP_PAUSE_FILE"])
        flag.write_text(str(os.getpid()))
        deadline = time.monotonic() + 600
        while flag.exists() and time.monotonic() < deadline:
            time.sleep(0.05)

"""Write access to a DATA_DIR: its writer lock, then the recovery of a half-done ingest commit.

The lock itself is :func:`satp.locks.folder_lock` (generic: any folder); what a
DATA_DIR adds is that a writer first finishes an ingest commit a killed process
left half done (:func:`satp.data.ingest.stage.recover`), so the tables it reads
are consistent. It lives in the data layer because it knows the ingest's
journal; :mod:`satp.locks` imports nothing above it.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator

from satp.locks import folder_lock


@contextlib.contextmanager
def data_folder(data_dir: str | os.PathLike, wait: bool | float = False) -> Iterator[Path]:
    """Hold DATA_DIR's writer lock (:func:`satp.locks.folder_lock`; re-entrant, ``wait`` as there) and
    finish any ingest commit a killed process left half done before the block runs."""
    from satp.data.ingest.stage import recover  # here: satp.data.ingest itself takes this lock

    with folder_lock(data_dir, wait=wait) as folder:
        recover(folder)
        yield folder


__all__ = ["data_folder"]

"""The online tests read the session's smoke run (tests/conftest.py ``smoke_template``; every stage incl. calibrate)."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def smoke_out(smoke_template) -> Path:
    return smoke_template[0]


@pytest.fixture(scope="session")
def smoke_run(smoke_out) -> Path:
    return smoke_out / "run"

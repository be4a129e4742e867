"""Fixtures shared across the test tree.

``tiny_cached_run``: one tiny DATA_DIR + RUN_DIR (18 synthetic windows, V = 8,
seed 2; a 1-epoch GRIP++ predictor with 16 channels; its stage-1 cache), trained
once per session and copied for every module that asks, so modules may change
their copy freely.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from satp.models.grip import GripConfig

TINY_GRIP = GripConfig(channels=16, hidden=8, n_blocks=1)


@pytest.fixture(scope="session")
def _tiny_cached_template(tmp_path_factory) -> Path:
    from satp.stages.cache import build_cache
    from satp.stages.predictor import train_predictor
    from tests._dummies import make_windows

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("tiny-template")
    make_windows(root / "data" / "windows", n_samples=18, V=8, seed=2)
    train_predictor(root / "data", root / "run", epochs=1, batch_size=6, device="cpu", config=TINY_GRIP, quiet=True)
    build_cache(root / "run", device="cpu", batch_size=6, quiet=True)
    return root


@pytest.fixture(scope="module")
def tiny_cached_run(_tiny_cached_template, tmp_path_factory) -> Path:
    """A private copy of the session's tiny run: ROOT with ROOT/data and ROOT/run."""
    dst = tmp_path_factory.mktemp("tiny") / "root"
    shutil.copytree(_tiny_cached_template, dst)
    return dst


@pytest.fixture(scope="session")
def smoke_template(tmp_path_factory) -> tuple[Path, dict]:
    """``satp run pipeline/smoke.toml`` once per session -> (out folder, run_pipeline's result).

    Read-only: a test that re-runs or changes the run takes :func:`smoke_copy`.
    ``SATP_TEST_SMOKE_OUT=<dir>`` reuses an existing smoke out folder (for iterating on tests).
    """
    import os

    from satp.pipeline.runner import PIPELINE_DIR, run_pipeline

    given = os.environ.get("SATP_TEST_SMOKE_OUT")
    if given:
        return Path(given), {}
    out = tmp_path_factory.mktemp("smoke-template") / "out"
    return out, run_pipeline(PIPELINE_DIR / "smoke.toml", out, quiet=True)


@pytest.fixture(scope="module")
def smoke_copy(smoke_template, tmp_path_factory) -> tuple[Path, dict]:
    """A private copy of the session's smoke run (the folder is relocatable) -> (out folder, result)."""
    out, res = smoke_template
    dst = tmp_path_factory.mktemp("smoke") / "out"
    shutil.copytree(out, dst, symlinks=True)
    return dst, res

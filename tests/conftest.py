"""Fixtures shared across the test tree.

``tiny_cached_run``: one tiny DATA_DIR + RUN_DIR (18 synthetic windows, V = 8,
seed 2; a 1-epoch GRIP++ predictor with 16 channels; its stage-1 cache), trained
once per session and copied for every module that asks, so modules may change
their copy freely.

``smoke_template``: ``satp run pipeline/smoke.toml`` once per session, read-only;
``smoke_copy`` is a module's private copy.

Under pytest-xdist (``make test`` runs ``pytest -n 2 --dist loadfile``) each worker
uses one intra-op thread (two workers on two cores), and the session templates
are built once per test run, not once per worker: the first worker that asks
builds it under a file lock in the run's shared temporary folder, the others
wait for it and read the same folder.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Callable

import pytest
import torch
from filelock import FileLock

from satp.models.grip import GripConfig

TINY_GRIP = GripConfig(channels=16, hidden=8, n_blocks=1)

if os.environ.get("PYTEST_XDIST_WORKER"):
    # one thread per worker: two workers on two cores, and subprocesses the tests start inherit it
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"
    torch.set_num_threads(1)


def shared_once(tmp_path_factory, name: str, build: Callable[[Path], dict | None]) -> tuple[Path, dict]:
    """A folder ``name`` filled by ``build(folder)`` once per test run -> (folder, build's JSON-able result).

    Without xdist: a fresh temporary folder. Under xdist: one folder in the temporary
    root shared by the run's workers (``getbasetemp().parent``), built by the first worker
    under a file lock; the result is kept beside it as ``name.json`` for the others.
    """
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        root = tmp_path_factory.mktemp(name)
        return root, build(root) or {}
    base = tmp_path_factory.getbasetemp().parent
    root, done = base / name, base / f"{name}.json"
    with FileLock(str(base / f"{name}.lock")):
        if not done.exists():
            shutil.rmtree(root, ignore_errors=True)  # a worker that failed half-way
            root.mkdir()
            res = build(root) or {}
            done.write_text(json.dumps(res))
        return root, json.loads(done.read_text())


def _build_tiny(root: Path) -> None:
    from satp.stages.cache import build_cache
    from satp.stages.predictor import train_predictor
    from tests._dummies import make_windows

    torch.set_num_threads(1)
    make_windows(root / "data" / "windows", n_samples=18, V=8, seed=2)
    train_predictor(root / "data", root / "run", epochs=1, batch_size=6, device="cpu", config=TINY_GRIP, quiet=True)
    build_cache(root / "run", device="cpu", batch_size=6, quiet=True)


@pytest.fixture(scope="session")
def _tiny_cached_template(tmp_path_factory) -> Path:
    return shared_once(tmp_path_factory, "tiny-template", _build_tiny)[0]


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
    from satp.pipeline.runner import PIPELINE_DIR, run_pipeline

    given = os.environ.get("SATP_TEST_SMOKE_OUT")
    if given:
        return Path(given), {}
    root, res = shared_once(tmp_path_factory, "smoke-template",
                            lambda root: run_pipeline(PIPELINE_DIR / "smoke.toml", root / "out", quiet=True))
    return root / "out", res


@pytest.fixture
def short_smoke_config(tmp_path) -> Path:
    """pipeline/smoke.toml with 0.2 synthetic minutes per recording (1.0 there), in ``tmp_path``: for the tests
    that run its first stages and check what a run records, skips, reports or resumes, not the data."""
    from satp.pipeline.runner import PIPELINE_DIR

    text = (PIPELINE_DIR / "smoke.toml").read_text()
    assert text.count("minutes = 1.0") == 2  # [synth.sind] and [synth.interaction]
    cfg = tmp_path / "smoke_short.toml"
    cfg.write_text(text.replace("minutes = 1.0", "minutes = 0.2"))
    return cfg


@pytest.fixture(scope="module")
def smoke_copy(smoke_template, tmp_path_factory) -> tuple[Path, dict]:
    """A private copy of the session's smoke run (the folder is relocatable) -> (out folder, result)."""
    out, res = smoke_template
    dst = tmp_path_factory.mktemp("smoke") / "out"
    shutil.copytree(out, dst, symlinks=True)
    return dst, res


# The files that take longest (one process, the session's smoke run built beforehand; measured 2026-12-23 at nice 10
# under load from other jobs, so only their order means something): under xdist they are handed out right after
# the file that builds the smoke run, so that no long file starts last while the other worker has nothing left to
# do. The two that do not read the smoke run come first (the other worker runs them while the smoke run is being
# built), then the two that do, longest first.
SLOW_FILES = (
    "tests/test_real_samples.py",
    "tests/test_real_gl.py",
    "tests/cli/test_user_paths.py",
    "tests/pipeline/test_assess.py",
)


def pytest_configure(config):
    """Under xdist keep the order :func:`pytest_collection_modifyitems` gives: pytest-xdist >= 3.7 would otherwise
    hand out ``--dist loadfile``'s files by their number of tests, most first (``--loadscope-reorder``, on by
    default), which puts the long files with few tests (a pipeline run and two checks on it) at the very end."""
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(session, config, items):
    """Under xdist: the first file that reads the session's smoke run goes first, then :data:`SLOW_FILES`, the other
    files that read the smoke run (they re-run stages of it: longer than most), and the rest.

    ``--dist loadfile`` hands out files in this order (:func:`pytest_configure`), so one worker builds the smoke run
    at the start while the other works through the long files that do not need it; the long files go early and the
    short ones fill the end, when the two workers then finish close together. Without xdist the order is kept.
    """
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    smoke = [it.nodeid.split("::")[0] for it in items if "smoke_template" in it.fixturenames]
    light = [f for f in smoke if f not in SLOW_FILES]
    first = (light or smoke or [None])[0]
    rest = set(smoke) - {first}

    def rank(it) -> tuple[int, int]:
        f = it.nodeid.split("::")[0]
        if f == first:
            return 0, 0
        if f in SLOW_FILES:
            return 1, SLOW_FILES.index(f)
        return (2 if f in rest else 3), 0

    items[:] = sorted(items, key=rank)  # stable: the order inside each group is pytest's

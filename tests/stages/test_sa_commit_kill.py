"""A retrained SA module and its diagnostics are seen together (issue 34 item 2): `satp train sa --force` is
killed with a real SIGKILL at every step of its commit (``SATP_KILL_AT=train.commit:<step>``); a reader then
finishes the half-done commit and sees the old module with its table or the new one with its own, never a mix
(the diagnostics' ``checkpoint_hash`` names the module folder's ``best.pt``); the same command run again
instead finishes the commit before its skip check, so it leaves no journal or staging folder behind."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest

import satp.stages.sa as S
from satp.commit import journals
from satp.io import file_hash, read_parquet_metadata
from satp.query import query

VARIANT = "concat-lstm-distance"
STEPS = ["staged", "journal", f"table:sa__{VARIANT}.parquet", "folder", "done"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "POLARS_MAX_THREADS": "1"}


@pytest.fixture(scope="module")
def old_run(tiny_cached_run):
    """The tiny run with one trained module (the old state) and its best.pt hash."""
    run = tiny_cached_run / "run"
    S.train_sa(run, epochs=1, batch_size=8, device="cpu", quiet=True)
    return tiny_cached_run, file_hash(run / "sa" / VARIANT / "best.pt")


def _consistent(run) -> str:
    """The hash of the module the diagnostics were made from; asserts it is the module folder's."""
    ck = file_hash(run / "sa" / VARIANT / "best.pt")
    assert read_parquet_metadata(run / "diagnostics" / f"sa__{VARIANT}.parquet")["checkpoint_hash"] == ck
    return ck


@pytest.mark.parametrize("step", STEPS)
def test_a_kill_at_each_train_commit_step_leaves_the_module_and_its_table_together(old_run, step, tmp_path, capsys):
    src, old_hash = old_run
    root = tmp_path / "root"
    shutil.copytree(src, root)
    run = root / "run"
    proc = subprocess.run([sys.executable, "-m", "satp.cli", "train", "sa", str(run), "--epochs", "2",
                           "--batch-size", "8", "--device", "cpu", "--seed", "1", "--force"],
                          env={**ENV, "SATP_KILL_AT": f"train.commit:{step}"}, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == -9, proc.stderr  # really killed there
    again = tmp_path / "again"
    shutil.copytree(root, again)  # the same killed state, for the writer run again (no reader in between)
    n = query(run, f"SELECT count(*) AS n FROM diagnostics WHERE variant = '{VARIANT}'", fmt="json")  # settles
    assert '"n":' in n.replace(" ", "")
    assert not journals(run)
    ck = _consistent(run)
    assert (ck == old_hash) == (step == "staged")  # before the journal: the old pair; after it: the new pair
    # the same command run again (without --force, as a resumed `satp run` does) finishes the commit first: after
    # the journal its manifest is the new module's, so it skips, leaving no journal or staging folder behind
    capsys.readouterr()
    res = S.train_sa(again / "run", epochs=2, batch_size=8, device="cpu", seed=1, quiet=True)
    assert not journals(again / "run") and not [p.name for p in (again / "run").iterdir() if ".tmp-" in p.name]
    assert res["skipped"] == (step != "staged"), res
    ck_again = _consistent(again / "run")  # the module with its own table
    assert ck_again == ck if step != "staged" else ck_again != old_hash  # the killed command's module, or a new one

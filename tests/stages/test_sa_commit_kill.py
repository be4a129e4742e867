"""A retrained SA module and its diagnostics are seen together (issue 34 item 2): `satp train sa --force` is
killed with a real SIGKILL at every step of its commit (``SATP_KILL_AT=train.commit:<step>``); a reader then
finishes the half-done commit and sees the old module with its table or the new one with its own, never a mix
(the diagnostics' ``checkpoint_hash`` names the module folder's ``best.pt``); the same command run again
instead finishes the commit before its skip check, so it leaves no journal or staging folder behind.

The command is killed at each step by :func:`tests._commit_kill.kill_each`: one process imports torch and trains
the new module once, and at ``train.commit:staged`` forks one child per step that goes on with the commit to
its real SIGKILL there (what a ``kill -9`` of ``satp train sa`` at that step leaves)."""

from __future__ import annotations

import shutil

import pytest

import satp.stages.sa as S
from satp.commit import journals
from satp.io import file_hash, read_parquet_metadata
from satp.query import query
from tests._commit_kill import group, kill_each

VARIANT = "concat-lstm-distance"
STEPS = ["staged", "journal", f"table:sa__{VARIANT}.parquet", "folder", "done"]
#: the killed command, run in the tiny root (run/, data/); the driver's writers see one thread (_commit_kill.CLEAN_ENV)
ARGV = ["train", "sa", "run", "--epochs", "2", "--batch-size", "8", "--device", "cpu", "--seed", "1", "--force"]
PRELOAD = ["satp.cli", "satp.cli.train", "satp.stages.sa", "satp.engine.training", "satp.query"]


@pytest.fixture(scope="module")
def old_run(tiny_cached_run):
    """The tiny run with one trained module (the old state) and its best.pt hash."""
    run = tiny_cached_run / "run"
    S.train_sa(run, epochs=1, batch_size=8, device="cpu", quiet=True)
    return tiny_cached_run, file_hash(run / "sa" / VARIANT / "best.pt")


@pytest.fixture(scope="module")
def killed(old_run, tmp_path_factory):
    """Per step: the tiny root as `satp train sa --force` killed there by a real SIGKILL left it."""
    g, cases = group("train", old_run[0], tmp_path_factory.mktemp("sa-kills"), STEPS, {"argv": ARGV})
    kill_each([g], PRELOAD)  # asserts that each kill died by SIGKILL at its step
    return cases


def _consistent(run) -> str:
    """The hash of the module the diagnostics were made from; asserts it is the module folder's."""
    ck = file_hash(run / "sa" / VARIANT / "best.pt")
    assert read_parquet_metadata(run / "diagnostics" / f"sa__{VARIANT}.parquet")["checkpoint_hash"] == ck
    return ck


@pytest.mark.parametrize("step", STEPS)
def test_a_kill_at_each_train_commit_step_leaves_the_module_and_its_table_together(old_run, killed, step, tmp_path,
                                                                                   capsys):
    _, old_hash = old_run
    root = tmp_path / "root"
    shutil.copytree(killed[step], root, symlinks=True)  # what the kill at the step left (really killed there)
    run = root / "run"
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

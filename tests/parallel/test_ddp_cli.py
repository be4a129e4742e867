"""``satp train predictor|sa|baseline ensemble`` data-parallel on 2 CPU processes (torchrun, gloo).

The commands as a user runs them: ``--nproc 2`` (the command re-runs itself
under torchrun), and ``torchrun -m satp`` itself. Rank 0 alone stages,
commits and prints; a kill mid-training resumes to the uninterrupted run's
curve; the checkpoints load in one process.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests._dummies import make_windows

SATP = [sys.executable, "-m", "satp"]
TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "satp"]
TRAIN = ["--epochs", "3", "--batch-size", "3", "--device", "cpu"]


def _run(args: list[str], cwd: Path, **env) -> subprocess.CompletedProcess:
    return subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1", **env})


def _ok(p: subprocess.CompletedProcess) -> dict:
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout)  # one JSON document: printed by rank 0 only


def _curve(run: Path, sub: str = "predictor") -> list[float]:
    return [json.loads(line)["train_loss"] for line in (run / sub / "train_log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    r = tmp_path_factory.mktemp("ddp-cli")
    make_windows(r / "data" / "windows", n_samples=18, V=8, seed=2)
    return r


@pytest.fixture(scope="module")
def two(root) -> tuple[Path, dict]:
    """RUN_DIR ``two``: the predictor trained on 2 processes (relative paths, from ROOT)."""
    res = _ok(_run([*SATP, "train", "predictor", "data", "--run", "two", *TRAIN, "--nproc", "2"], root))
    return root / "two", res


@pytest.fixture(scope="module")
def cached(root, two) -> dict:
    """``satp cache two`` in one process: the 2-process checkpoint loads there (and ``held`` copies the cached run)."""
    return _ok(_run([*SATP, "cache", "two", "--device", "cpu"], root))


def test_predictor_on_two_processes_is_written_once_skips_and_loads_in_one(root, two, cached):
    run, res = two
    assert res["skipped"] is False and res["epochs_run"] == 3
    pdir = run / "predictor"
    assert json.loads((pdir / "budget.json").read_text())["world_size"] == 2
    assert len(_curve(run)) == 3  # rank 0 logged each epoch once
    # no staging folder nor journal left (the run folder's lock file stays: satp.commit committed under it)
    assert not [p.name for p in run.iterdir() if p.name.startswith(".") and not p.name.startswith(".satp.lock")]
    # one process's run on the same global batches starts alike (per-rank BatchNorm statistics and dropout
    # draws differ, so the curves are close, not equal; the exact match is tests/parallel/test_ddp.py's)
    one = _ok(_run([*SATP, "train", "predictor", "data", "--run", "one", *TRAIN], root))
    assert _curve(run)[0] == pytest.approx(_curve(root / "one")[0], rel=0.3)
    assert one["parameters"] == res["parameters"]
    again = _ok(_run([*SATP, "train", "predictor", "data", "--run", "two", *TRAIN, "--nproc", "2"], root))
    assert again["skipped"] is True
    assert cached["skipped"] is False and (run / "cache" / "manifest.json").exists()  # the checkpoint, in one process


def test_a_killed_two_process_run_resumes_to_the_uninterrupted_curve(root, two):
    killed = _run([*SATP, "train", "predictor", "data", "--run", "kill", *TRAIN, "--nproc", "2"], root,
                  SATP_KILL_AT="train.epoch:2")
    assert killed.returncode != 0
    assert not (root / "kill" / "predictor").exists()  # nothing committed
    resumed = _run([*SATP, "train", "predictor", "data", "--run", "kill", *TRAIN, "--nproc", "2"], root)
    _ok(resumed)
    assert "resuming after epoch 2 of 3 (2 processes)" in resumed.stderr
    assert _curve(root / "kill") == pytest.approx(_curve(two[0]), rel=1e-6)


def _rank_pid(launcher: int, rank: int) -> int | None:
    """The pid of torchrun's worker ``rank`` (a child of the ``launcher`` process with ``RANK=rank``)."""
    for d in Path("/proc").iterdir():
        try:
            if (d.name.isdigit() and int((d / "stat").read_text().rpartition(")")[2].split()[1]) == launcher
                    and f"RANK={rank}".encode() in (d / "environ").read_bytes().split(b"\0")):
                return int(d.name)
        except OSError:  # a process that ended meanwhile
            continue
    return None


def _waiting(launcher: int, rank: int, polls: int = 5, timeout: float = 60.0) -> None:
    """Return once worker ``rank``'s main thread has been asleep (state S: blocked, e.g. in a gloo barrier) for
    ``polls`` polls 0.1 s apart in a row, or after ``timeout`` s; without /proc: after 3 s."""
    pid = _rank_pid(launcher, rank) if Path("/proc/self/stat").exists() else None
    if pid is None:
        time.sleep(3.0)
        return
    asleep, deadline = 0, time.monotonic() + timeout
    while asleep < polls and time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{pid}/task/{pid}/stat").read_text().rpartition(")")[2].split()[0]
        except OSError:  # it ended: nothing more to wait for
            return
        asleep = asleep + 1 if state == "S" else 0
        time.sleep(0.1)


@pytest.fixture(scope="module")
def held(root, two, cached) -> dict:
    """``torchrun -m satp train sa`` (2 epochs) on a copy of the cached ``two`` with rank 1 held after training, before it
    loads best.pt from the staging folder; released once rank 0 waits (:func:`_waiting`: at the barrier before the
    commit, or, were that barrier missing, at the one after it). One launch serves the two tests below (each
    launch of 2 ranks imports torch three times): what a 2-process SA training writes, and that rank 0 does not
    commit while rank 1 still reads the staging folder.

    -> {run, flag_seen, committed_while_held, returncode, stdout, stderr}."""
    run = root / "sa_run"
    shutil.copytree(two[0], run)  # with its cache (``cached``)
    flag = root / "held.flag"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "SATP_PAUSE_AT": "sa.trained:rank1", "SATP_PAUSE_FILE": str(flag)}
    p = subprocess.Popen([*TORCHRUN, "train", "sa", "sa_run", "--epochs", "2", "--device", "cpu"], cwd=root,
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen, committed = False, None
    try:
        for _ in range(1200):
            if flag.exists() or p.poll() is not None:
                break
            time.sleep(0.1)
        seen = flag.exists()
        if seen:
            _waiting(p.pid, rank=0)  # rank 0 has finished its own work
            committed = [str(f) for f in (run / "sa").glob("concat-*/best.pt")]  # must stay empty while rank 1 is held
            flag.unlink()
        out, err = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
    return {"run": run, "flag_seen": seen, "committed_while_held": committed, "returncode": p.returncode,
            "stdout": out, "stderr": err}


def test_torchrun_trains_sa_and_an_ensemble_member(root, held):
    run = held["run"]
    assert held["returncode"] == 0, held["stderr"][-3000:]
    res = json.loads(held["stdout"])  # one JSON document: printed by rank 0 only
    sub = f"sa/{res['variant']}"
    assert json.loads((run / sub / "budget.json").read_text())["world_size"] == 2
    assert len(_curve(run, sub)) == 2
    assert (run / "diagnostics" / f"sa__{res['variant']}.parquet").exists()
    ens = _ok(_run([*SATP, "train", "baseline", "ensemble", "data", "--run", "sa_run", "--members", "2",
                    "--epochs", "1", "--batch-size", "3", "--device", "cpu", "--nproc", "2"], root))
    assert ens["members"][0]["skipped"] is True and ens["members"][1]["skipped"] is False  # member 0: the predictor
    member = run / "baselines" / "ensemble" / "member_1"
    assert json.loads((member / "budget.json").read_text())["world_size"] == 2


def test_the_commit_waits_for_every_rank_to_finish_with_the_staging_folder(held):
    """Rank 1 held after training, before it loads best.pt from the staging folder: rank 0 must not commit
    (move that folder) until rank 1 is done, or rank 1 fails on a missing file (a CI flake of 2026-12-18)."""
    assert held["flag_seen"], "rank 1 never reached the pause point"
    assert held["committed_while_held"] == []  # nothing committed while rank 1 is held
    assert held["returncode"] == 0, held["stderr"][-3000:]
    assert json.loads(held["stdout"])["skipped"] is False
    assert list((held["run"] / "sa").glob("concat-*/best.pt"))


@pytest.mark.parametrize("args", [
    [*SATP, "train", "baseline", "mu", "data", "--run", "two", "--device", "cpu", "--nproc", "2"],
    [*TORCHRUN, "cache", "two", "--device", "cpu"],
])
def test_what_cannot_train_data_parallel_is_refused_in_one_line(root, two, args):
    p = _run(args, root)
    assert p.returncode != 0
    assert "data-parallel" in p.stderr

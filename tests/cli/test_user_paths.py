"""The commands as a user types them: relative paths, another working folder, a moved --out folder.

Runs the real ``satp`` command in a subprocess from a temporary working
folder that is not the repository, on ``pipeline/smoke.toml`` with a relative
``--out`` (the session's smoke run copied there, its later stages recomputed
by that command); then queries and reports it, moves the whole folder elsewhere and
queries and reports it again (issue 13). The ``satp`` that runs is a
*non-editable* install: a wheel built from this checkout, installed into a
fresh virtual environment that borrows only the third-party packages of the
test environment, so the package must find its own schemas and configs.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from satp.contracts.paths import record_path, resolve_recorded, run_data_dir, write_run_json
from satp.pipeline.runner import PIPELINE_DIR


REPO = Path(__file__).resolve().parents[2]
_PY: dict[str, str] = {}


def clean_env(**extra: str) -> dict[str, str]:
    """This process's environment without what points Python at another checkout (issue 34): no PYTHONPATH,
    PYTHONHOME, PYTHONSTARTUP, PYTHONUSERBASE or VIRTUAL_ENV, so the subprocess imports the installed copy only."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP", "PYTHONUSERBASE", "VIRTUAL_ENV")}
    return {**env, **extra}


def installed_python(root: Path) -> str:
    """A fresh venv under ``root`` with satp installed from a wheel of this checkout (built once)."""
    if "py" not in _PY:
        subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                        "-w", str(root / "wheel"), str(REPO)], check=True, capture_output=True, env=clean_env())
        venv = root / "venv"
        subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, env=clean_env())
        py = venv / "bin" / "python"
        site = subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                              check=True, capture_output=True, text=True, env=clean_env()).stdout.strip()
        wheel = next((root / "wheel").glob("satp-*.whl"))
        subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps",
                        str(wheel)], check=True, capture_output=True, env=clean_env())
        deps = Path(sysconfig.get_paths()["purelib"])  # polars, torch, ... (not satp: that one is editable)
        (Path(site) / "zz_test_deps.pth").write_text(f"{deps}\n")
        _PY["py"] = str(py)
    return _PY["py"]


#: one intra-op thread in every `satp` this file starts, as the test workers use (tests/conftest.py): the other
#: worker keeps the second core busy, and two threads on one busy core wait on each other at every op
THREADS = {"OMP_NUM_THREADS": "1"}


def satp(*args: str, cwd: Path, check: bool = True) -> subprocess.CompletedProcess:
    env = clean_env(**THREADS)
    py = _PY.get("py", sys.executable)
    p = subprocess.run([py, "-m", "satp", *args], cwd=cwd, env=env, capture_output=True, text=True)
    if check and p.returncode != 0:
        raise AssertionError(f"satp {' '.join(args)} exited {p.returncode}:\n{p.stderr[-3000:]}")
    return p


# `python -m satp ARGS` for each case, each in a process of its own forked from one interpreter that has
# imported satp.cli and the libraries the commands load (torch, polars, duckdb, pydantic, matplotlib) once:
# every case gets the command's own exit status, stdout and stderr, as a fresh `satp` gives them, without
# an interpreter start-up and those imports per case (seconds each on 2 cores)
_EACH = r"""
import json, os, runpy, sys, traceback
# once, before the forks (no torch thread is started before them)
import duckdb, matplotlib.pyplot, polars, pydantic, torch  # noqa: F401
import satp.cli, satp.pipeline.runner, satp.query, satp.report.build  # noqa: F401
cases, outdir = json.loads(sys.argv[1]), sys.argv[2]
codes = []
for i, args in enumerate(cases):
    sys.stdout.flush(); sys.stderr.flush()
    pid = os.fork()
    if pid == 0:
        for fd, name in ((1, "out"), (2, "err")):
            os.dup2(os.open(os.path.join(outdir, f"{i}.{name}"), os.O_WRONLY | os.O_CREAT | os.O_TRUNC), fd)
        sys.argv = ["satp", *args]
        code = 0
        try:
            runpy.run_module("satp", run_name="__main__", alter_sys=True)
        except SystemExit as e:  # what the interpreter does with it
            code = e.code if isinstance(e.code, int) else 0 if e.code is None else (print(e.code, file=sys.stderr), 1)[1]
        except BaseException:
            traceback.print_exc()
            code = 1
        sys.stdout.flush(); sys.stderr.flush()
        os._exit(code)
    codes.append(os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]))
print(json.dumps(codes))
"""


def satp_each(cases: list[tuple[str, ...]], cwd: Path) -> list[subprocess.CompletedProcess]:
    """``satp *args`` for every case in ``cases``, each its own process from ``cwd`` (see ``_EACH``)."""
    outdir = cwd / ".satp_each"
    outdir.mkdir()
    py = _PY.get("py", sys.executable)
    d = subprocess.run([py, "-c", _EACH, json.dumps(cases), str(outdir)], cwd=cwd, env=clean_env(**THREADS),
                       capture_output=True, text=True, check=True)
    codes = json.loads(d.stdout.strip().splitlines()[-1])
    assert len(codes) == len(cases), d.stdout
    return [subprocess.CompletedProcess([py, "-m", "satp", *args], code, (outdir / f"{i}.out").read_text(),
                                        (outdir / f"{i}.err").read_text())
            for i, (args, code) in enumerate(zip(cases, codes))]


# what the installed `satp run` recomputes on the copied smoke run: joint (the cheapest stage that writes run.json)
# and every stage after it, which read the schemas (evaluate, calibrate) and the recorded paths (predictors, report)
RERUN = "joint"


@pytest.fixture(scope="module")
def user_dir(tmp_path_factory, smoke_template):
    """A working folder outside the repository holding a copy of the smoke config and a finished run.

    The run is the session's smoke run (tests/conftest.py) copied to ``runs/smoke`` without its run.json;
    the installed ``satp run my.toml --out runs/smoke --force joint`` from this folder then trains the joint
    model and runs every stage after it (evaluate, calibrate, predictors, replay, report) with the relative
    ``--out``, and writes run.json afresh. A second whole smoke run would test the same paths: of the smoke run's
    348 s of stage time (nice 10 at load ~8 on 2 cores, 2026-12-23) these stages took 137 s; this fixture took
    267 s against 351 s for the whole smoke run in its place (the two started 45 s apart, nice 10, load 2-4.5).
    The predictors stage reruns (downstream of joint) but keeps what of cv_python is unchanged (its predictions,
    floors, SA variant, metrics and calibration: satp.pipeline.predictors) and rebuilds its report.
    """
    cwd = tmp_path_factory.mktemp("user")
    py = installed_python(tmp_path_factory.mktemp("install"))
    where = subprocess.run([py, "-c", "import satp, satp.contracts.schemas as s; print(satp.__file__, s.SCHEMA_DIR)"],
                           cwd=cwd, capture_output=True, text=True, check=True, env=clean_env()).stdout
    assert str(REPO) not in where, where  # the installed copy, not this checkout
    assert where.startswith(str(Path(py).parents[1])), where  # nor any other checkout on PYTHONPATH
    shutil.copy(PIPELINE_DIR / "smoke.toml", cwd / "my.toml")
    shutil.copytree(smoke_template[0], cwd / "runs" / "smoke", symlinks=True)
    (cwd / "runs" / "smoke" / "run" / "run.json").unlink()
    p = satp("run", "my.toml", "--out", "runs/smoke", "--quiet", "--force", RERUN, cwd=cwd)
    return cwd, p


def test_run_with_relative_paths_ends_with_headline_and_report(user_dir):
    cwd, p = user_dir
    assert "SAS ADE / SAS FDE" in p.stdout
    assert p.stdout.strip().splitlines()[-1] == "report: runs/smoke/report/index.html"
    assert (cwd / "runs/smoke/report/index.html").stat().st_size > 10_000
    assert p.stderr == ""  # --quiet: nothing but errors on the terminal
    rec = json.loads((cwd / "runs/smoke/run/run.json").read_text())  # written by this run (the copy had none)
    assert rec["data_dir"] == "../data" and "data_dir_abs" not in rec
    ran = {s: json.loads((cwd / f"runs/smoke/manifests/{s}.json").read_text())["run"]["config"]
           for s in (RERUN, "evaluate", "calibrate", "predictors", "report")}
    assert ran == dict.fromkeys(ran, "../../../my.toml")  # recomputed here, recorded relative to manifests/


def test_query_and_report_relative(user_dir):
    cwd, _ = user_dir
    q = satp("query", "runs/smoke", "SELECT count(*) AS n FROM tracks", "--format", "json", cwd=cwd)
    assert json.loads(q.stdout)[0]["n"] > 0
    q = satp("query", "runs/smoke/run", "SELECT count(DISTINCT record) AS n FROM windows", "--format", "json", cwd=cwd)
    assert json.loads(q.stdout)[0]["n"] == 6  # 5 SinD records + 1 INTERACTION file, via run.json's data_dir
    r = satp("report", "runs/smoke/run", "--out", "reports/mine", cwd=cwd)
    assert (cwd / "reports/mine/index.html").exists() and r.stdout.strip().endswith("index.html")


def test_moved_out_folder_still_opens(user_dir, tmp_path):
    cwd, _ = user_dir
    moved = tmp_path / "elsewhere" / "copy"
    shutil.copytree(cwd / "runs/smoke", moved)
    other = tmp_path / "cwd2"
    other.mkdir()
    for target in ("../elsewhere/copy", "../elsewhere/copy/run"):  # the out folder and the run folder inside
        q = satp("query", target, "SELECT count(*) AS n FROM windows", "--format", "json", cwd=other)
        assert json.loads(q.stdout)[0]["n"] > 0
    satp("report", "../elsewhere/copy/run", "--out", "rep", cwd=other)
    assert (other / "rep/index.html").exists()
    # re-running the config on the moved folder recomputes nothing
    shutil.copy(PIPELINE_DIR / "smoke.toml", other / "my.toml")
    p = satp("run", "my.toml", "--out", "../elsewhere/copy", cwd=other)
    assert "running" not in p.stderr and "up to date, skipped" in p.stderr


def test_demo_command_with_relative_out(user_dir):
    """`satp demo` is `satp run` on pipeline/demo.toml; on the finished smoke run it ends the same way."""
    cwd, _ = user_dir
    p = satp("demo", "--config", "my.toml", "--out", "runs/smoke", cwd=cwd)
    assert "SAS ADE / SAS FDE" in p.stdout
    assert p.stdout.strip().splitlines()[-2:] == [  # the smoke run, like the demo, trains one seed
        "seeds: one seed for every method (no spread: an order between two methods may flip with the seed or the CPU)",
        "report: runs/smoke/report/index.html"]
    assert "up to date, skipped" in p.stderr and "running" not in p.stderr


def test_bad_arguments_are_one_line_and_exit_2(tmp_path):
    cases = [
        ("run", "missing.toml"),
        ("query", "nowhere", "SELECT 1"),
        ("report", "nowhere", "--out", "r"),
        ("cache", "nowhere"),
        ("evaluate", "nowhere"),
        ("train", "sa", "nowhere"),
        ("diagnose", "nowhere", "--method", "ensemble"),
        ("ingest", "sind", "nowhere", "--out", "d"),
        ("build-windows", "nowhere"),
        ("train", "predictor", "nowhere", "--run", "r", "--device", "cuda:7"),
        ("train", "baseline", "mu", "nowhere", "--run", "r"),
        ("train", "joint", "nowhere", "--run", "r"),
        ("synth", "sind", "o", "--records", "0"),
        ("resample", "nowhere"),
        ("calibrate", "nowhere"),
        ("bench-inference", "nowhere"),
        ("assess", "nowhere", "nowhere2", "--dataset", "sind", "--out", "o"),
        ("replay", "nowhere", "nowhere2"),
        ("status", "nowhere"),
        ("demo", "--config", "nowhere.toml"),
    ]
    for args, p in zip(cases, satp_each(cases, tmp_path)):
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), (args, p.stderr)
        assert "Traceback" not in p.stderr


def test_verbose_shows_the_traceback(tmp_path):
    p = satp("--verbose", "cache", "nowhere", cwd=tmp_path, check=False)
    assert p.returncode != 0 and "Traceback" in p.stderr


def test_version_and_group_help_have_examples(tmp_path):
    from satp import __version__

    assert satp("--version", cwd=tmp_path).stdout.strip() == f"satp {__version__}"
    for group in ("synth", "train", "ingest"):
        assert "Example: satp" in satp(group, "--help", cwd=tmp_path).stdout


@pytest.mark.parametrize("anchor,target,stored", [
    ("/a/run", "/a/data", "../data"),
    ("/a/out/run", "/a/out/run/sub", "sub"),
    ("/a/run", "/a/run", "."),
])
def test_record_path_is_relative_to_the_recording_file(anchor, target, stored):
    assert record_path(target, anchor) == stored
    assert resolve_recorded(stored, anchor) == Path(target)


def test_old_run_json_keeps_opening(tmp_path, monkeypatch):
    """Runs written before the rule: data_dir as typed (relative to the old working folder) + data_dir_abs."""
    out = tmp_path / "runs" / "demo"
    (out / "data").mkdir(parents=True)
    (out / "run").mkdir()
    old = {"data_dir": "runs/demo/data", "data_dir_abs": str(out / "data")}
    (out / "run" / "run.json").write_text(json.dumps(old))
    assert run_data_dir(out / "run") == out / "data"  # the absolute path still exists
    old["data_dir_abs"] = "/gone/data"  # moved: the typed path from the working folder of the time
    (out / "run" / "run.json").write_text(json.dumps(old))
    monkeypatch.chdir(tmp_path)
    assert run_data_dir(out / "run").resolve() == (out / "data").resolve()
    monkeypatch.chdir(out / "run")  # from anywhere else: the `satp run` layout, run/ beside data/
    assert run_data_dir(out / "run") == out / "data"
    write_run_json(out / "run", out / "data")  # rewritten in the new form
    assert json.loads((out / "run" / "run.json").read_text())["data_dir"] == "../data"


def test_missing_data_dir_names_what_run_json_says(tmp_path):
    (tmp_path / "run").mkdir()
    write_run_json(tmp_path / "run", tmp_path / "data")
    with pytest.raises(FileNotFoundError, match=r"run.json: data_dir '../data' does not exist"):
        run_data_dir(tmp_path / "run")


def test_ingest_says_on_the_terminal_what_a_record_lacks(tmp_path, capsys):
    """Missing files, a record that yields no tracks and a skipped hidden folder are said, not only reported."""
    from satp.data.ingest import ingest_sind
    from satp.data.synth import synth_sind

    raw = tmp_path / "raw"
    folders = synth_sind(raw, records=3, minutes=0.2, seed=4)
    (folders[1] / "Ped_smoothed_tracks.csv").unlink()  # some files missing
    for f in ("Veh_smoothed_tracks.csv", "Ped_smoothed_tracks.csv"):  # metadata only
        (folders[2] / f).unlink()
    hidden = folders[0].parent / ".backup"
    shutil.copytree(folders[0], hidden / folders[0].name)
    ingest_sind(raw, tmp_path / "data")
    err = capsys.readouterr().err
    assert f"note: sind record {folders[1].name}: missing Ped_smoothed_tracks.csv" in err
    assert f"warning: sind record {folders[2].name}: no tracks written" in err
    assert f"note: skipped hidden folder {hidden}" in err


def test_assess_with_relative_paths_and_a_moved_result(user_dir, tmp_path):
    """`satp assess` from another working folder with relative paths; the result folder moves and still opens."""
    cwd, _ = user_dir
    satp("synth", "interaction", "newraw", "--scenario", "SYN_Other", "--minutes", "1", "--seed", "7", cwd=cwd)
    p = satp("assess", "runs/smoke", "newraw", "--dataset", "interaction", "--out", "assessed", cwd=cwd)
    assert (cwd / "assessed" / "report" / "index.html").exists(), p.stdout
    moved = tmp_path / "moved"
    shutil.copytree(cwd / "assessed", moved)
    q = satp("query", str(moved), "SELECT DISTINCT record FROM predictions", "--format", "json", cwd=tmp_path)
    assert {r["record"] for r in json.loads(q.stdout)} == {"SYN_Other_000"}
    satp("report", str(moved / "run"), "--out", "rep2", cwd=tmp_path)
    assert (tmp_path / "rep2" / "index.html").exists()

"""Start-up of the ``satp`` command (issue 31): ``satp --help``, ``satp query`` and ``satp status``
import no heavy library they do not use, and the commands that need no torch (the data stages, evaluate,
calibrate, report) import none. A behaviour test (which modules get imported, read from
``sys.modules`` of a fresh interpreter), not a timing test.
"""

from __future__ import annotations

import inspect
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
HEAVY = ("torch", "matplotlib", "sklearn", "polars", "scipy")


def _loaded(code: str) -> dict[str, bool]:
    """Which of HEAVY (and pyarrow, pydantic, duckdb) a fresh interpreter has imported after ``code``."""
    probe = ("import sys, json\n" + code + "\n"
             f"print(json.dumps({{m: m in sys.modules for m in {HEAVY + ('pyarrow', 'pydantic', 'duckdb')!r}}}))")
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=120,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_importing_the_cli_loads_no_heavy_library():
    got = _loaded("import satp.cli")
    assert not any(got[m] for m in HEAVY), got
    assert not got["pyarrow"] and not got["pydantic"] and not got["duckdb"], got  # not even these


def test_help_loads_no_heavy_library():
    got = _loaded("from satp.cli import app\n"
                  "from typer.testing import CliRunner\n"
                  "r = CliRunner().invoke(app, ['--help'])\n"
                  "assert r.exit_code == 0 and 'build-windows' in r.output, r.output")
    assert not any(got[m] for m in HEAVY), got


def test_the_modules_query_and_status_need_load_no_torch():
    got = _loaded("import satp.cli, satp.query, satp.pipeline.status")
    assert not any(got[m] for m in HEAVY), got


#: the modules of the commands that use no torch: the data stages (whose per-record functions every ray / dask /
#: process-pool worker of satp.parallel.map_records imports to unpickle them), export-targets, evaluate,
#: calibrate (its slices read the windows lazily), the predictors' table, the efficiency table and the Markdown
#: results; the HTML report's satp.report.build draws with matplotlib but needs no torch either
NO_TORCH = ("satp.contracts.window_store", "satp.data.ingest", "satp.data.resample", "satp.data.windows",
            "satp.data.targets", "satp.eval.evaluate", "satp.eval.calibrate", "satp.eval.slices",
            "satp.eval.predictors", "satp.eval.efficiency", "satp.report", "satp.report.markdown")


def test_the_modules_of_the_commands_without_torch_load_no_torch():
    got = _loaded(f"import {', '.join(NO_TORCH)}")
    assert not got["torch"] and not got["matplotlib"] and not got["sklearn"] and not got["scipy"], got
    got = _loaded("import satp.report.build")
    assert not got["torch"] and not got["sklearn"], got


def test_build_windows_and_the_markdown_results_load_no_torch(tmp_path):
    """The commands themselves (imports inside their functions included): `satp build-windows` on a record and
    `satp report RUN --markdown FILE` on a fake run."""
    import numpy as np

    from tests._report_fake import make_fake_run
    from tests.windows_helpers import random_record, write_record

    data = tmp_path / "data"
    write_record(data, random_record(np.random.default_rng(9), 5, 20))
    out = make_fake_run(tmp_path / "out", n_samples=12, V=4, baselines=False)
    md = tmp_path / "results.md"
    got = _loaded("from satp.cli import app\n"
                  "from typer.testing import CliRunner\n"
                  f"r = CliRunner().invoke(app, ['build-windows', {str(data)!r}, '--max-agents', '8', '--allow-empty'])\n"
                  "assert r.exit_code == 0 and 'n_samples' in r.output, r.output\n"
                  f"r = CliRunner().invoke(app, ['report', {str(out)!r}, '--markdown', {str(md)!r}])\n"
                  "assert r.exit_code == 0, r.output")
    assert not got["torch"] and not got["matplotlib"] and not got["sklearn"], got
    assert (data / "windows" / "meta.json").exists() and "SAS ADE" in md.read_text()


def test_status_of_a_pipeline_folder_loads_no_torch(tmp_path):
    """`satp status DIR` on a folder whose manifests record a config: read without importing a stage function."""
    man = tmp_path / "out" / "manifests"
    man.mkdir(parents=True)
    cfg = ROOT / "pipeline" / "smoke.toml"
    (man / "synth.json").write_text(json.dumps({"stage": "synth", "key": "x", "run": {"config": str(cfg), "overrides": []}}))
    got = _loaded("from satp.cli import app\n"
                  "from typer.testing import CliRunner\n"
                  f"r = CliRunner().invoke(app, ['status', {str(tmp_path / 'out')!r}])\n"
                  "assert r.exit_code == 0, r.output\n"
                  "assert 'stale' in r.output and 'smoke.toml' in r.output, r.output")
    assert not any(got[m] for m in HEAVY), got


def test_query_loads_no_torch(tmp_path):
    import polars as pl

    run = tmp_path / "run"
    (run / "predictions").mkdir(parents=True)
    pl.DataFrame({"method": ["predictor"], "fde": [1.5]}).write_parquet(run / "predictions" / "predictor__default.parquet")
    got = _loaded("from satp.cli import app\n"
                  "from typer.testing import CliRunner\n"
                  f"r = CliRunner().invoke(app, ['query', {str(run)!r}, 'SELECT count(*) AS n FROM predictions'])\n"
                  "assert r.exit_code == 0 and '(1 rows)' in r.output, r.output")
    assert not got["torch"] and not got["matplotlib"] and not got["sklearn"], got


def test_build_windows_defaults_are_the_library_s():
    """The CLI spells build_windows's defaults (so start-up imports no torch); they must stay equal."""
    from typer.main import get_command

    from satp.cli import app
    from satp.data.windows import build_windows

    cmd = get_command(app).commands["build-windows"]
    lib = inspect.signature(build_windows).parameters
    for p in cmd.params:
        if p.name in lib and p.name not in ("splits", "require_splits") and lib[p.name].default is not inspect.Parameter.empty:
            assert p.default == lib[p.name].default, p.name


@pytest.mark.parametrize("args", [["calibrate", "--bogus", "x"], ["calibrate"], ["train", "sa"],
                                  ["run", "smoke", "--until"], ["train", "baseline", "nope", "d", "--run", "r"],
                                  ["replay", "r"], ["query", "."], ["ingest", "sind", "x"]])
def test_usage_errors_are_one_line_exit_2(args):
    out = subprocess.run([sys.executable, "-m", "satp", *args], cwd=ROOT, capture_output=True, text=True, timeout=120,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "COLUMNS": "80"})
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), out.stderr
    assert "╭" not in out.stderr and "Usage:" not in out.stderr
    assert "--help" in lines[0]  # says where to look


def test_shell_completion_is_offered(monkeypatch):
    import typer._completion_shared
    import typer.completion
    from typer.testing import CliRunner

    from satp.cli import app

    # typer detects the user's shell from the parent processes (shellingham); under a test runner's worker
    # (pytest-xdist, CI) there may be none, so the shell is given here: the test is about what satp offers
    for mod in (typer.completion, typer._completion_shared):
        monkeypatch.setattr(mod, "_get_shell_name", lambda: "bash")
    res = CliRunner().invoke(app, ["--show-completion", "bash"], prog_name="satp")
    assert res.exit_code == 0, res.output
    assert "_SATP_COMPLETE=complete_bash" in res.output and "complete " in res.output
    assert "--install-completion" in CliRunner().invoke(app, ["--help"], prog_name="satp").output

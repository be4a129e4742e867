"""The ``--help`` examples chain (issue 31): run one after another, in pipeline order, on the default
output of ``satp synth sind``, they make a runnable pipeline: every split of the default fractions
gets windows, so training finds a val split and ``satp calibrate`` finds calib rows.

The whole chain (training with --epochs 1, through ``satp report``) was run once by hand on
2026-12-20 (2 min 12 s of CPU on the 2-core dev machine); here only the data steps run, which
is where the split fractions decide.
"""

from __future__ import annotations

import json
import re
import shlex

from typer.main import get_command
from typer.testing import CliRunner

from satp.cli import app

#: the commands a user runs by hand, in order (satp --help lists them so)
CHAIN = [("synth", "sind"), ("ingest", "sind"), ("resample",), ("build-windows",), ("train", "predictor"),
         ("cache",), ("train", "sa"), ("evaluate",), ("calibrate",), ("report",)]


def example(words: tuple[str, ...]) -> list[str]:
    """The arguments of the ``Example: satp ...`` line of a command's help (without a trailing '(then: ...)')."""
    cmd = get_command(app)
    for w in words:
        cmd = cmd.commands[w]
    m = re.search(r"Example: satp (.+)", cmd.help or "")
    assert m, f"satp {' '.join(words)} --help has no example"
    return shlex.split(re.sub(r"\s+\(.*\)\s*$", "", m.group(1)))


def test_examples_name_the_folders_the_one_before_wrote():
    """Each example reads what an earlier one wrote: runs/raw/sind -> runs/data -> runs/run -> runs/report."""
    made: set[str] = set()
    for words in CHAIN:
        args = example(words)
        assert args[:len(words)] == list(words)
        paths = [a for a in args if a.startswith("runs/")]
        reads = [p for p in paths if p not in made]
        writes = {"synth": {"runs/raw/sind", "runs/raw/sind.png"}, "ingest": {"runs/data"}, "train": {"runs/run"},
                  "report": {"runs/report"}}.get(words[0], set())
        assert set(reads) <= writes, f"satp {' '.join(words)} example reads {reads}, which no earlier example wrote"
        made |= set(paths)


def test_default_splits_of_the_synth_default_are_all_non_empty(tmp_path, monkeypatch):
    """synth sind -> ingest -> resample -> build-windows, exactly as their examples say."""
    monkeypatch.chdir(tmp_path)
    runner = CliRunner()
    for words in CHAIN[:4]:
        args = example(words)
        res = runner.invoke(app, args)
        assert res.exit_code == 0, (args, res.output)
    rep = json.loads(res.output[res.output.index("{"):])
    per = rep["samples_per_split"]
    assert set(per) >= {"train", "val", "calib", "test"} and all(per[s] > 0 for s in ("train", "val", "calib", "test")), per
    assert rep["n_records"] == 10

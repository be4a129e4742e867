"""The budget table reads committed trainings only: a staging folder's budget.json (a training running or killed
beside the committed model) is not a result (it showed an ensemble as under-trained on the real run)."""

from __future__ import annotations

import json

from satp.report.budget import training_budgets


def _budget(folder, steps):
    folder.mkdir(parents=True)
    (folder / "budget.json").write_text(json.dumps({"steps": steps, "epochs": 10, "best_epoch": 9}))


def test_a_staging_folder_is_not_a_training(tmp_path):
    run = tmp_path / "run"
    _budget(run / "predictor", 1630)
    _budget(run / "baselines" / "ensemble" / "seed1" / "baselines" / "ensemble" / "member_1", 1630)
    _budget(run / "baselines" / "ensemble" / "seed1" / "baselines" / "ensemble" / ".member_2.new", 652)
    _budget(run / "sa" / ".concat-lstm-distance.new", 10)
    df = training_budgets(run)
    assert sorted(df["steps"].to_list()) == [1630, 1630]
    assert 652 not in df["steps"].to_list() and 10 not in df["steps"].to_list()

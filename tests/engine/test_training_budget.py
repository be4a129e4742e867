"""Early stopping and the recorded training budget of satp.engine.training.fit, on a tiny dummy model."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn

from satp.engine.training import IndexDataset, TrainConfig, budget, fit, load_checkpoint


def _fit(tmp_path, vals, patience, epochs=10, out="m", min_steps=None, val_rows=None):
    torch.manual_seed(0)
    model = nn.Linear(1, 1)
    calls = iter(vals)
    res = fit(model, IndexDataset(range(10)), lambda m, b: m(b.float()[:, None]).pow(2).mean(),
              lambda m: {"val_loss": next(calls)}, tmp_path / out,
              TrainConfig(epochs=epochs, batch_size=4, patience=patience, min_steps=min_steps), quiet=True,
              val_rows=val_rows)
    return model, res


def test_stops_after_patience_epochs_without_improvement(tmp_path):
    vals = [5.0, 4.0, 3.0, 3.5, 3.2, 3.1, 1.0, 0.5, 0.4, 0.3]
    _, res = _fit(tmp_path, vals, patience=3)
    b = res["budget"]
    assert [h["epoch"] for h in res["history"]] == [1, 2, 3, 4, 5, 6]  # 3 epochs after the best (3) without gain
    assert b == {"epochs": 6, "max_epochs": 10, "best_epoch": 3, "steps": 18, "samples_per_epoch": 10,
                 "seconds": b["seconds"], "batch_size": 4, "lr": 1e-3, "patience": 3, "stopped_early": True,
                 "converged": True, "min_steps": None, "val_rows": None}
    assert load_checkpoint(tmp_path / "m" / "best.pt")["epoch"] == 3
    assert json.loads((tmp_path / "m" / "budget.json").read_text())["best_epoch"] == 3


def test_no_patience_runs_every_epoch_and_flags_a_still_improving_curve(tmp_path):
    vals = [5.0, 4.0, 3.0, 2.0]
    _, res = _fit(tmp_path, vals, patience=None, epochs=4)
    b = res["budget"]
    assert (b["epochs"], b["best_epoch"], b["stopped_early"], b["converged"]) == (4, 4, False, False)


def test_flat_last_five_epochs_count_as_converged():
    hist = [{"epoch": i + 1, "val_loss": v, "seconds": 1.0, "samples": 8, "steps": 2}
            for i, v in enumerate([3.0, 2.0, 1.000, 0.999, 0.998, 0.997, 0.996])]
    b = budget(hist, hist[-1], TrainConfig(epochs=7), False)
    assert b["best_epoch"] == 7 and b["converged"] and b["steps"] == 14 and b["seconds"] == 7.0


def test_a_stopped_run_does_not_resume_training(tmp_path):
    vals = [5.0, 4.0, 6.0, 6.0]
    _fit(tmp_path, vals, patience=2)
    _, again = _fit(tmp_path, [], patience=2)  # val_fn is never called again
    assert again["epochs_run"] == 0 and again["budget"]["epochs"] == 4 and again["budget"]["stopped_early"]


def test_min_steps_trains_past_the_epoch_cap_and_holds_early_stopping(tmp_path):
    # 10 samples at batch 4: 3 steps per epoch; min_steps 20 needs 7 epochs although epochs = 2, and the
    # patience-1 stop that would come after epoch 2 waits until epoch 7 (21 steps)
    vals = [5.0, 6.0, 7.0, 8.0, 9.0, 9.5, 9.9, 1.0]
    _, res = _fit(tmp_path, vals, patience=1, epochs=2, min_steps=20, val_rows=123)
    b = res["budget"]
    assert [h["epoch"] for h in res["history"]] == [1, 2, 3, 4, 5, 6, 7]
    assert (b["steps"], b["max_epochs"], b["best_epoch"], b["min_steps"], b["val_rows"]) == (21, 7, 1, 20, 123)
    assert json.loads((tmp_path / "m" / "budget.json").read_text())["min_steps"] == 20


def test_min_steps_lets_early_stopping_fire_once_reached(tmp_path):
    vals = [5.0, 6.0, 7.0, 8.0, 9.0, 9.5]
    _, res = _fit(tmp_path, vals, patience=2, epochs=10, min_steps=6)
    assert [h["epoch"] for h in res["history"]] == [1, 2, 3]  # 9 steps >= 6 by the patience stop after epoch 3


def test_min_steps_is_left_out_of_the_config_dict_when_unset():
    assert "min_steps" not in TrainConfig().to_dict()
    assert TrainConfig(min_steps=5).to_dict()["min_steps"] == 5
    assert TrainConfig(epochs=2, batch_size=4, min_steps=20).epoch_cap(10) == 7
    assert TrainConfig(epochs=9, batch_size=4, min_steps=20).epoch_cap(10) == 9


@pytest.mark.parametrize("kw,msg", [
    ({"min_steps": 0}, "min_steps = 0"), ({"min_steps": 2.5}, "min_steps = 2.5"),
    ({"epochs": 0}, "epochs = 0"), ({"epochs": "two"}, "epochs = 'two'"), ({"batch_size": 0}, "batch_size = 0"),
    ({"lr": -1.0}, "lr = -1.0"), ({"patience": 0}, "patience = 0"),
])
def test_bad_budget_values_are_refused_before_anything_runs(kw, msg):
    with pytest.raises(ValueError, match=msg):
        TrainConfig(**kw)

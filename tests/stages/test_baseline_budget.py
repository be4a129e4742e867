"""A baseline's budget is the stage-1 predictor's, each value overridable (the demo gives the AE its own)."""

from satp.contracts.layout import RunLayout
from satp.engine.training import TrainConfig, save_checkpoint
from satp.stages.baselines.common import budget

PREDICTOR = TrainConfig(epochs=9, batch_size=8, lr=3e-3, step_size=4, patience=3, seed=0)


def _run(tmp_path):
    p = RunLayout(tmp_path).predictor_checkpoint()
    p.parent.mkdir(parents=True)
    save_checkpoint(p, {"train_config": PREDICTOR.to_dict()})
    return tmp_path


def test_a_baseline_inherits_the_predictors_budget(tmp_path):
    assert budget(_run(tmp_path), None, None, None, 7) == TrainConfig(**{**PREDICTOR.to_dict(), "seed": 7})


def test_every_budget_value_is_overridable(tmp_path):
    b = budget(_run(tmp_path), 16, 32, 1e-3, 0, patience=5, step_size=8)
    assert (b.epochs, b.batch_size, b.lr, b.patience, b.step_size) == (16, 32, 1e-3, 5, 8)
    assert (b.gamma, b.grad_clip) == (PREDICTOR.gamma, PREDICTOR.grad_clip)


def test_without_a_predictor_the_default_budget(tmp_path):
    assert budget(tmp_path, None, None, None, 0) == TrainConfig()

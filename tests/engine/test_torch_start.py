"""satp.engine.torch_start: satp trains without importing torch._dynamo, exactly as torch would, and gives
torch.optim back as torch shipped it the moment anything imports dynamo."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch.optim.optimizer import _use_grad_for_differentiable

from satp.engine import torch_start

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def probe(tmp_path_factory) -> dict:
    """tests/engine/_torch_start_run.py in a fresh process (one, for every test below: it imports dynamo)."""
    p = subprocess.run([sys.executable, "-m", "tests.engine._torch_start_run", str(tmp_path_factory.mktemp("ts"))],
                       cwd=ROOT, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)})
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout)


def test_the_wrappers_of_this_torch_are_found(probe):
    """Fails when a torch release changes its wrappers so that nothing (or less) is patched any more."""
    assert probe["patched"]["disabled"] == ["Optimizer.add_param_group", "Optimizer.load_state_dict",
                                            "Optimizer.state_dict", "Optimizer.zero_grad"]
    assert "Adam.step" in probe["patched"]["steps"] and "SGD.step" in probe["patched"]["steps"]
    assert probe["counts"] == {"disabled": 4, "steps": len(probe["patched"]["steps"])}
    assert probe["finder_before"] is True


def test_training_resuming_and_scripting_never_import_dynamo(probe):
    assert probe["ours"]["seen"] == {"fit": False, "resume": False, "steps": False, "script": False}
    assert probe["theirs"]["seen"] == {"fit": True, "resume": True, "steps": True, "script": True}  # the reference


def test_results_equal_torchs_own_optimiser_exactly(probe):
    ours, theirs = probe["ours"], probe["theirs"]
    assert ours["start"] == theirs["start"] == 2 and len(ours["history"]) == 2  # it resumed after epoch 2
    for key in ("fit_losses", "fit_params", "params", "exp_avg_sq", "lr", "history"):
        assert ours[key] == theirs[key], key
    assert ours["lr"] == [1e-2 * 0.5 ** 3]


def test_importing_dynamo_restores_torch_optim(probe):
    assert probe["restored"] == {"next_finder_asked": True, "no_cached_disable": True, "step_is_torchs": True}
    # and a compiled function calling zero_grad runs through dynamo's real disable
    assert probe["compiled"] == {"y": [0.0, 2.0, 4.0], "grads_cleared": True, "real_disable": True}


def test_ddp_is_built_without_dynamo_exactly_as_torchs_own(probe):
    """torch_start.ddp: DistributedDataParallel's constructor and forward without importing dynamo; the stand-in's
    mode is the real dynamo's default, and importing dynamo gives _inside_ddp_forward torch's real disable."""
    ours, theirs = probe["ddp_before"], probe["ddp_after"]
    assert ours["dynamo_built"] is False and ours["dynamo_after_backward"] is False and ours["disable"] == "fn"
    assert theirs["mode"] == torch_start._DEFAULT_DDP_MODE == "ddp_optimizer"
    assert ours["python_reducer"] is theirs["python_reducer"] is False
    assert theirs["disable"] == "real" and ours["stand_in_left"] is theirs["stand_in_left"] is False
    assert ours["grads"] == theirs["grads"]


class _Toy(torch.optim.Optimizer):
    def __init__(self, params):
        super().__init__(params, {"lr": 0.5, "differentiable": False})

    @torch._disable_dynamo
    def halve(self):
        for g in self.param_groups:
            g["lr"] /= 2

    @_use_grad_for_differentiable
    def step(self, closure=None):
        for g in self.param_groups:
            for p in g["params"]:
                p.add_(p.grad, alpha=-g["lr"])


def _cells(fn) -> dict:
    return dict(zip(fn.__code__.co_freevars, (c.cell_contents for c in fn.__closure__)))


def test_patch_and_restore_a_class_constructed_in_between():
    halve_fn = _cells(_Toy.__dict__["halve"])["fn"]
    theirs = _Toy.__dict__["step"]
    undo = torch_start._patch([_Toy])
    assert undo.disabled == [halve_fn] and halve_fn.__dict__["__dynamo_disable"] is halve_fn
    ours = _Toy.__dict__["step"]
    assert undo.steps == [(_Toy, "step", theirs, ours)] and ours is not theirs and ours.__wrapped__ is not None
    p = torch.nn.Parameter(torch.tensor([1.0, 2.0]))
    opt = _Toy([p])  # Optimizer._patch_step_function: _Toy.step = profile_hook_step(ours)
    assert _cells(_Toy.__dict__["step"])["func"] is ours
    p.grad = torch.tensor([1.0, -1.0])
    opt.halve()
    with torch.enable_grad():
        opt.step()  # in grad mode the in-place update of a leaf that requires grad would raise: it ran without
        assert torch.is_grad_enabled()  # and grad mode is back, as torch's _use_grad leaves it
    assert p.tolist() == [0.75, 2.25] and p.grad_fn is None
    undo.restore()
    assert "__dynamo_disable" not in halve_fn.__dict__
    assert _cells(_Toy.__dict__["step"])["func"] is theirs and _Toy.__dict__["step"].__wrapped__ is theirs
    assert undo.disabled == [] and undo.steps == []


def test_a_changed_torch_is_left_alone(monkeypatch):
    """Wrappers whose code is not torch's (or a _use_grad whose body uses other names) are not touched."""
    monkeypatch.setattr(torch_start, "_USE_GRAD_NAMES", ("torch._dynamo",))
    monkeypatch.setattr(torch_start, "_DISABLE_CODE", torch_start._probe.__code__)
    before = dict(vars(_Toy))
    halve_fn = _cells(_Toy.__dict__["halve"])["fn"]
    undo = torch_start._patch([_Toy])
    assert undo.disabled == [] and undo.steps == [] and dict(vars(_Toy)) == before
    assert "__dynamo_disable" not in halve_fn.__dict__

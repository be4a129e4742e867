"""Run by tests/engine/test_torch_start.py in a fresh process (``python -m tests.engine._torch_start_run DIR``):
trains with satp's engine while torch._dynamo is not imported, imports it, trains the same again with torch.optim
as torch shipped it, and prints one JSON document of what it saw."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
from torch import nn

from satp.engine import torch_start, training
from satp.engine.training import IndexDataset, TrainConfig

DYNAMO = "torch._dynamo"


def _model() -> nn.Module:
    return nn.Sequential(nn.Linear(3, 5), nn.ReLU(), nn.Linear(5, 2))


def run(out: Path) -> dict:
    """fit (DataLoader, Adam, StepLR, clip_grad_norm_, torch.save) 2 epochs, resume from its last.pt (torch.load,
    load_state_dict of model, optimiser and scheduler), 2 more steps, then the inference plan's TorchScript:
    the parameters and optimiser state after each, and whether torch._dynamo was imported by then."""
    seen: dict[str, bool] = {}
    torch.manual_seed(0)
    x = torch.randn(12, 3)
    model = _model()
    cfg = TrainConfig(epochs=2, batch_size=4, lr=1e-2, step_size=1, gamma=0.5, grad_clip=0.5, seed=3)
    res = training.fit(model, IndexDataset(range(12)), lambda m, b: m(x[b]).pow(2).mean(),
                       lambda m: {"val_loss": float(m(x).pow(2).mean())}, out, cfg, quiet=True)
    seen["fit"] = DYNAMO in sys.modules
    again = _model()
    opt, sched, history, _, start, _ = training._start(again, list(again.parameters()), cfg, out / "last.pt",
                                                      "cpu", None)
    seen["resume"] = DYNAMO in sys.modules
    for _ in range(2):
        opt.zero_grad()
        again(x).pow(2).mean().backward()
        opt.step()
    sched.step()
    seen["steps"] = DYNAMO in sys.modules
    from satp.models import fast
    fast._scripted_loop()
    seen["script"] = DYNAMO in sys.modules
    state = opt.state_dict()
    return {"seen": seen, "start": start, "history": [h["train_loss"] for h in history],
            "fit_losses": [h["train_loss"] for h in res["history"]],
            "fit_params": [p.tolist() for p in model.parameters()],
            "params": [p.tolist() for p in again.parameters()],
            "exp_avg_sq": [state["state"][i]["exp_avg_sq"].tolist() for i in sorted(state["state"])],
            "lr": sched.get_last_lr()}


def _inner_fn(wrapper):
    return dict(zip(wrapper.__code__.co_freevars, (c.cell_contents for c in wrapper.__closure__)))


def main(root: Path) -> dict:
    counts = torch_start.install()
    undo = torch_start._installed
    patched = {"disabled": sorted(f.__qualname__ for f in undo.disabled),
               "steps": sorted(f"{c.__name__}.{n}" for c, n, _, _ in undo.steps)}
    ours = run(root / "patched")
    ddp_before = _ddp(root)
    finder_before = undo in sys.meta_path
    asked = []  # a finder right after ours: the import machinery must still ask it for dynamo

    class _Spy:
        def find_spec(self, name, path=None, target=None):
            asked.append(name)

    sys.meta_path.insert(sys.meta_path.index(undo) + 1, _Spy())

    import torch._dynamo  # the finder gives torch.optim back as torch shipped it, before dynamo's first line runs

    opt_cls = torch.optim.Optimizer
    step_func = _inner_fn(torch.optim.Adam.__dict__["step"])["func"]  # profile_hook_step's (Adam was constructed)
    restored = {"next_finder_asked": "torch._dynamo" in asked,
                "no_cached_disable": all("__dynamo_disable" not in _inner_fn(opt_cls.__dict__[n])["fn"].__dict__
                                         for n in ("add_param_group", "zero_grad", "state_dict", "load_state_dict")),
                "step_is_torchs": step_func.__code__ is torch_start._USE_GRAD_CODE}
    theirs = run(root / "stock")
    ddp_after = _ddp(root, stock=True)
    ddp_after["mode"] = torch._dynamo.utils.get_optimize_ddp_mode()  # what torch_start.ddp's stand-in answered
    import torch.distributed as dist

    dist.destroy_process_group()
    # a compiled function calling zero_grad: torch's inner now caches and runs dynamo's real disable
    model = _model()
    opt = torch.optim.Adam(model.parameters())
    model(torch.ones(1, 3)).sum().backward()

    def f(t):
        opt.zero_grad()
        return t * 2

    y = torch.compile(f, backend="eager")(torch.arange(3.0))
    zero_grad = _inner_fn(opt_cls.__dict__["zero_grad"])["fn"]
    compiled = {"y": y.tolist(), "grads_cleared": all(p.grad is None for p in model.parameters()),
                "real_disable": getattr(zero_grad.__dict__.get("__dynamo_disable"), "_torchdynamo_disable", False)}
    return {"counts": counts, "patched": patched, "finder_before": finder_before, "ours": ours,
            "restored": restored, "theirs": theirs, "compiled": compiled, "ddp_before": ddp_before,
            "ddp_after": ddp_after}


def _ddp(root: Path, stock: bool = False) -> dict:
    """torch_start.ddp (``stock``: torch's own DistributedDataParallel) on a 1-process gloo group, a forward and
    backward through it: whether dynamo was imported by then, the reducer it chose, _inside_ddp_forward's cached
    disable, the gradients."""
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    if not dist.is_initialized():
        dist.init_process_group("gloo", init_method=f"file://{root / 'pg'}", rank=0, world_size=1)
    torch.manual_seed(0)
    model = _model()
    wrapped = DistributedDataParallel(model) if stock else torch_start.ddp(model)
    built = DYNAMO in sys.modules
    wrapped(torch.ones(2, 3)).pow(2).sum().backward()
    fn = _inner_fn(_inner_fn(DistributedDataParallel.__dict__["_inside_ddp_forward"])["func"])["fn"]
    cached = fn.__dict__.get("__dynamo_disable")
    return {"dynamo_built": built, "dynamo_after_backward": DYNAMO in sys.modules,
            "python_reducer": wrapped._use_python_reducer, "stand_in_left": "_dynamo" in torch.__dict__ and
            isinstance(torch.__dict__["_dynamo"], torch_start._DynamoStandIn),
            "disable": "none" if cached is None else "fn" if cached is fn else
            "real" if getattr(cached, "_torchdynamo_disable", False) else "other",
            "grads": [p.grad.tolist() for p in model.parameters()]}


if __name__ == "__main__":
    print(json.dumps(main(Path(sys.argv[1]))))

"""Train without importing ``torch._dynamo`` (issue 31): :func:`install`, called once by :mod:`satp.engine.training`.

Why: torch.optim's optimiser methods are wrapped so that a ``torch.compile`` does not trace into them, and
the wrappers import ``torch._dynamo`` on their first call, even when nothing is ever compiled:

- ``add_param_group`` (so every ``Optimizer(...)``), ``zero_grad``, ``state_dict`` and ``load_state_dict``
  are decorated with ``torch._disable_dynamo`` (torch/_compile.py), whose wrapper ``inner`` reads
  ``fn.__dynamo_disable`` and, when it is unset, does ``import torch._dynamo`` and caches
  ``torch._dynamo.disable(fn, recursive, wrapping=False)`` there;
- every ``step`` (Adam's, SGD's, ...) is decorated with ``_use_grad_for_differentiable``
  (torch/optim/optimizer.py), whose wrapper ``_use_grad`` does ``import torch._dynamo`` and calls
  ``torch._dynamo.graph_break()``, a no-op outside a compile, around the step run with grad mode set to
  ``defaults["differentiable"]``.

That import cost ~1.9 s of CPU in every training process: ``import torch`` 1.9-2.2 CPU-s, ``import torch,
torch._dynamo`` 3.9-4.2 CPU-s (torch 2.13.0 CPU, this 2-core AMD EPYC, load 4, 2026-12-23); the suite's
py-spy profile (same day) put ~48 CPU-s of it in its ``satp train`` subprocesses, kill-test drivers and
in-process fits. With :func:`install`, a tiny ``satp train predictor`` (tests/parallel's: 18 windows, 3
epochs) took 3.40 instead of 5.28 CPU-s and 6.7 instead of 11.0 s wall (medians of 5 interleaved runs each,
nice 10, load 4-5), with identical model, optimiser, scheduler and RNG states in ``last.pt``.

What :func:`install` does, while ``torch._dynamo`` is not imported (no compile can be under way then, so the
disable and the graph breaks are no-ops): for every ``_disable_dynamo``-wrapped function of torch.optim it
caches ``fn.__dynamo_disable = fn`` (``inner`` then calls ``fn`` directly), and it replaces every
``_use_grad`` step wrapper with :func:`_eager_use_grad`'s, the same body without the import and graph breaks.
It also puts a finder first on ``sys.meta_path`` that, when anything starts importing ``torch._dynamo``
(a user's ``torch.compile``, DDP's constructor, ...), undoes all of it before dynamo's first line runs:
from then on torch.optim is exactly what torch shipped (the ``inner`` wrappers import dynamo and cache the
real disable; the steps are torch's ``_use_grad``). Detection compares code objects with those of wrappers
built by torch's own decorators, so if torch changes these wrappers nothing matches and nothing is patched
(:func:`install` returns the counts; tests/engine/test_torch_start.py fails then). ``_use_grad`` is also
checked against the names its body used in torch 2.13.0 before its copy replaces it.

Data-parallel fits (:func:`ddp`, issue 31): ``DistributedDataParallel(...)`` reads
``torch._dynamo.utils.get_optimize_ddp_mode()`` in its constructor (``== "python_reducer"`` selects the
experimental Python reducer for compiled autograd) and its forward enters ``_inside_ddp_forward``, a
``_disable_dynamo(recursive=False)`` function; both import dynamo in every rank. While dynamo is not imported,
nothing can have set ``torch._dynamo.config.optimize_ddp`` (no environment variable sets it), so the mode is
the config's default, ``True`` -> ``"ddp_optimizer"``: :func:`ddp` builds the module with a stand-in for
``torch._dynamo`` on the ``torch`` module that answers exactly that (:class:`_DynamoStandIn`; anything else it
is asked for imports the real dynamo and answers from it), and gives ``_inside_ddp_forward`` the same
``__dynamo_disable = fn`` as torch.optim's functions (undone by the same finder).
"""

from __future__ import annotations

import functools
import sys
import types
from typing import Any, Callable

import torch
import torch.optim
import torch.optim.lr_scheduler
import torch.optim.optimizer as _optimizer

_DYNAMO = "torch._dynamo"


def _probe() -> None:
    """A function for torch's decorators to wrap: their wrappers' code objects identify the wrapped ones."""


_DISABLE_CODE = torch._disable_dynamo(_probe).__code__  # torch/_compile.py's ``inner``
_USE_GRAD_CODE = _optimizer._use_grad_for_differentiable(_probe).__code__  # optimizer.py's ``_use_grad``
#: ``_use_grad``'s names in torch 2.13.0: set grad mode to defaults["differentiable"], graph
#: break, call, graph break, restore grad mode. :func:`_eager_use_grad` copies that body, so a torch whose
#: ``_use_grad`` uses anything else keeps its own.
_USE_GRAD_NAMES = ("torch._dynamo", "cast", "Optimizer", "is_grad_enabled", "set_grad_enabled",
                   "defaults", "_dynamo", "graph_break")


def _closure(fn: types.FunctionType) -> dict[str, Any]:
    return {n: c.cell_contents for n, c in zip(fn.__code__.co_freevars, fn.__closure__ or ())}


def _eager_use_grad(func: Callable) -> Callable:
    """torch's ``_use_grad`` around ``func`` without ``import torch._dynamo`` and its (eager no-op) graph breaks."""

    def _use_grad(*args, **kwargs):
        self = args[0]
        prev_grad = torch.is_grad_enabled()
        try:
            torch.set_grad_enabled(self.defaults["differentiable"])
            ret = func(*args, **kwargs)
        finally:
            torch.set_grad_enabled(prev_grad)
        return ret

    functools.update_wrapper(_use_grad, func)
    return _use_grad


class _Undo:
    """What :func:`install` changed, and the ``sys.meta_path`` finder that restores it when dynamo is imported."""

    def __init__(self) -> None:
        self.disabled: list[types.FunctionType] = []  # functions given ``__dynamo_disable = fn``
        self.steps: list[tuple[type, str, types.FunctionType, types.FunctionType]] = []  # (cls, name, torch's, ours)

    def find_spec(self, name: str, path=None, target=None):
        if name == _DYNAMO:
            # left in sys.meta_path (empty from now on): the import machinery is looping over that list, and
            # removing this finder now would skip the next one for this very import
            self.restore(leave_finder=True)
        return None  # the import itself goes on, by the other finders

    def restore(self, leave_finder: bool = False) -> None:
        if self in sys.meta_path and not leave_finder:
            sys.meta_path.remove(self)
        for fn in self.disabled:
            if fn.__dict__.get("__dynamo_disable") is fn:
                del fn.__dict__["__dynamo_disable"]  # (not ``del fn.__dynamo_disable``: in a class it is mangled)
        for cls, name, theirs, ours in self.steps:
            for c in _with_subclasses(cls):  # a subclass constructed first holds its own profile_hook_step(ours)
                current = c.__dict__.get(name)
                if current is ours:
                    setattr(c, name, theirs)
                elif current is not None:  # Optimizer._patch_step_function wrapped ours in profile_hook_step
                    _swap_in_closure(current, ours, theirs)
        self.disabled.clear()
        self.steps.clear()


def _with_subclasses(cls: type) -> list[type]:
    out, todo = [], [cls]
    while todo:
        c = todo.pop()
        if c not in out:
            out.append(c)
            todo.extend(c.__subclasses__())
    return out


def _swap_in_closure(wrapper: Any, ours: Callable, theirs: Callable) -> None:
    for cell in getattr(wrapper, "__closure__", None) or ():
        if cell.cell_contents is ours:
            cell.cell_contents = theirs
    if getattr(wrapper, "__wrapped__", None) is ours:
        wrapper.__wrapped__ = theirs


_installed: _Undo | None = None


def _classes() -> list[type]:
    seen: list[type] = []
    for mod_name, mod in list(sys.modules.items()):
        if mod_name == "torch.optim" or mod_name.startswith("torch.optim."):
            for v in list(vars(mod).values()):
                if isinstance(v, type) and v.__module__.startswith("torch.optim") and v not in seen:
                    seen.append(v)
    return seen


def install() -> dict[str, int]:
    """Patch torch.optim as the module docstring says (once a process; nothing once ``torch._dynamo`` is in
    ``sys.modules``). Returns ``{"disabled": N, "steps": M}``, the functions patched (0, 0 when it did nothing)."""
    global _installed
    if _installed is None:
        if _DYNAMO in sys.modules:
            return {"disabled": 0, "steps": 0}
        _installed = _patch(_classes())
        sys.meta_path.insert(0, _installed)
    return {"disabled": len(_installed.disabled), "steps": len(_installed.steps)}


def _patch(classes: list[type]) -> _Undo:
    """Patch the wrapped functions of ``classes`` (see the module docstring); what it changed, to undo."""
    undo = _Undo()
    for cls in classes:
        for name, attr in list(vars(cls).items()):
            fn = attr
            while isinstance(fn, types.FunctionType):  # profile_hook_step(_use_grad(step)): follow ``func``
                if fn.__code__ is _DISABLE_CODE:
                    inner_fn = _closure(fn).get("fn")
                    if isinstance(inner_fn, types.FunctionType) and "__dynamo_disable" not in inner_fn.__dict__:
                        inner_fn.__dynamo_disable = inner_fn
                        undo.disabled.append(inner_fn)
                    break
                if fn.__code__ is _USE_GRAD_CODE:
                    func = _closure(fn).get("func")
                    if isinstance(func, types.FunctionType) and fn.__code__.co_names == _USE_GRAD_NAMES:
                        ours = _eager_use_grad(func)
                        if fn is attr:
                            setattr(cls, name, ours)
                        else:
                            _swap_in_closure(attr, fn, ours)
                        undo.steps.append((cls, name, fn, ours))
                    break
                nxt = _closure(fn).get("func")
                fn = nxt if nxt is not fn else None
    return undo


#: what ``torch._dynamo.utils.get_optimize_ddp_mode()`` returns while ``torch._dynamo.config.optimize_ddp``
#: has its default, ``True`` (torch 2.13.0's torch/_dynamo/config.py and utils.py; tests/parallel/test_ddp.py
#: checks it against the real dynamo)
_DEFAULT_DDP_MODE = "ddp_optimizer"


def _real_dynamo() -> types.ModuleType:
    """Import the real ``torch._dynamo`` (the stand-in taken off first; the finder restores torch.optim)."""
    import importlib

    if isinstance(torch.__dict__.get("_dynamo"), _DynamoStandIn):
        del torch._dynamo
    return importlib.import_module(_DYNAMO)


class _DynamoUtilsStandIn:
    def get_optimize_ddp_mode(self) -> str:
        return _DEFAULT_DDP_MODE

    def __getattr__(self, name: str) -> Any:
        return getattr(_real_dynamo().utils, name)


class _DynamoStandIn:
    """``torch._dynamo`` while :func:`ddp` builds the module: ``utils.get_optimize_ddp_mode()`` is the default
    mode; any other attribute imports the real dynamo (so a torch that asks for more gets what it would have)."""

    utils = _DynamoUtilsStandIn()

    def __getattr__(self, name: str) -> Any:
        return getattr(_real_dynamo(), name)


def ddp(module: torch.nn.Module, **kwargs: Any) -> torch.nn.Module:
    """``DistributedDataParallel(module, **kwargs)``, without importing ``torch._dynamo`` while :func:`install`'s
    patches are in place (see the module docstring); torch's own constructor, unchanged, otherwise."""
    from torch.nn.parallel import DistributedDataParallel

    if _installed is None or _DYNAMO in sys.modules or "_dynamo" in torch.__dict__:
        return DistributedDataParallel(module, **kwargs)
    if not any(fn.__qualname__.startswith("DistributedDataParallel.") for fn in _installed.disabled):
        more = _patch([DistributedDataParallel])  # _inside_ddp_forward's disable: a no-op outside a compile
        _installed.disabled.extend(more.disabled)
        _installed.steps.extend(more.steps)
    stand_in = _DynamoStandIn()
    torch._dynamo = stand_in
    try:
        return DistributedDataParallel(module, **kwargs)
    finally:
        if torch.__dict__.get("_dynamo") is stand_in:
            del torch._dynamo

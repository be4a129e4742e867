"""Type and range checks of a pipeline config's values, before any stage runs.

Each config table is the keyword arguments of one library function
(:func:`satp.pipeline.runner._targets`). Every value is validated with pydantic
against the annotation of the parameter it becomes, read from that function's
own signature (strict: ``"2"`` is not an integer, ``1`` is a valid float, a
string is a valid path), and then against the documented range of that
parameter in :data:`RANGES`, the one place ranges are written down (a
parameter name means the same thing in every table). The tables that have no
function (``[run]``, ``[ingest]``, ``[baselines]``, ``[report]``) have their
types in :data:`TOP_TYPES`.

An error names the file, the table, the key, the value and what is allowed::

    smoke.toml: [predictor] epochs = -1: Input should be greater than or equal to 1; allowed: an integer >= 1
"""

from __future__ import annotations

import functools
import inspect
import json
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Callable, Literal, Union

from pydantic import ConfigDict, Field, TypeAdapter, ValidationError

#: Documented range per parameter name (pydantic Field bounds: ge, gt, le, lt), applied to the
#: number(s) a value holds: a scalar, each item of a list, each value of a table.
RANGES: dict[str, dict[str, float]] = {
    # training (predictor, sa, joint, baselines)
    "epochs": {"ge": 1},
    "batch_size": {"ge": 1},
    "lr": {"gt": 0},
    "step_size": {"ge": 1},
    "gamma": {"gt": 0},
    "grad_clip": {"gt": 0},
    "patience": {"ge": 1},
    "min_steps": {"ge": 1},  # an integer, or "predictor" (the predictor's steps)
    "lam": {"ge": 0},
    "members": {"ge": 2},  # the ensemble: the stage-1 predictor is member 0
    "seed": {"ge": 0},
    "seeds": {"ge": 0},  # [sa] / [joint] / [baselines.<name>] seeds: one training per seed (runner)
    # synthetic data
    "records": {"ge": 1},
    "minutes": {"gt": 0},
    # resample
    "hz": {"gt": 0},
    "max_gap": {"gt": 0},
    # windows
    "history": {"ge": 1},
    "future": {"ge": 1},
    "stride": {"ge": 1},
    "max_agents": {"ge": 1},
    "neighbor_radius": {"gt": 0},
    "max_hop": {"ge": 0},
    # evaluate / calibrate
    "n_boot": {"ge": 0},
    "alphas": {"gt": 0, "lt": 1},
    "bounds_alphas": {"gt": 0, "lt": 1},
    "slice_alpha": {"gt": 0, "lt": 1},
    "recall": {"gt": 0, "le": 1},
    "budget": {"gt": 0, "lt": 1},
    "top_p": {"gt": 0, "le": 1},
    "eps": {"gt": 0},
    "failure_threshold": {"gt": 0},
    "step_tau": {"gt": 0},
    # bench
    "frames": {"ge": 1},
    "warmup": {"ge": 0},
    "threads": {"ge": 1},
}

#: Value types of the tables that are no function's keyword arguments.
TOP_TYPES: dict[str, dict[str, Any]] = {
    "run": {"name": str, "seed": int, "device": str, "description": str, "backend": Literal["local", "dask", "ray"],
            "workers": Annotated[int, Field(ge=1)]},
    "ingest": {"sind": str, "interaction": str},
    "baselines": {"methods": list[str]},
    "report": {"title": str},
}

#: Keys the runner reads itself from a function's table (no parameter of the function): their types.
RUNNER_TYPES: dict[str, Any] = {"seeds": list[int]}

_STRICT = ConfigDict(arbitrary_types_allowed=True, strict=True)
_LAX = ConfigDict(arbitrary_types_allowed=True)


class _Problem(ValueError):
    pass


@functools.lru_cache(maxsize=None)
def _adapter(ann: Any, strict: bool = True) -> TypeAdapter | None:
    try:
        return TypeAdapter(ann, config=_STRICT if strict else _LAX)
    except Exception:  # an annotation pydantic cannot build a schema for: the function checks it itself
        return None


@functools.lru_cache(maxsize=None)
def _range_adapter(key: str) -> TypeAdapter:
    return TypeAdapter(Annotated[float, Field(**RANGES[key])])


def _hints(fn: Callable) -> dict[str, Any]:
    try:
        return typing.get_type_hints(fn, include_extras=True)
    except Exception:  # unresolvable forward references: no type checks for this function
        return {}


def _mentions_path(ann: Any) -> bool:
    return ann is Path or any(_mentions_path(a) for a in typing.get_args(ann))


def _takes_table(ann: Any) -> bool:
    """True when the annotation accepts a TOML table as it is (a dict), not e.g. a dataclass built from one."""
    return ann is dict or typing.get_origin(ann) is dict or any(_takes_table(a) for a in typing.get_args(ann))


_NAMES = {int: ("an integer", "integers"), float: ("a number", "numbers"), bool: ("true or false", "booleans"),
          str: ("a string", "strings"), Path: ("a path", "paths"), dict: ("a table", "tables"),
          list: ("a list", "lists"), tuple: ("a list", "lists")}


def type_text(ann: Any, plural: bool = False) -> str:
    """A reader's name for an annotation: ``int | None`` -> 'an integer', ``list[str]`` -> 'a list of strings'."""
    origin, args = typing.get_origin(ann), typing.get_args(ann)
    if origin is Annotated:
        return type_text(args[0], plural)
    if origin in (Union, types.UnionType):
        parts = [type_text(a, plural) for a in args if a is not type(None)]
        return " or ".join(dict.fromkeys(parts)) or "None"
    if origin is Literal:
        return "one of " + ", ".join(json.dumps(a) for a in args)
    if origin in (list, tuple, set, frozenset):
        inner = [a for a in args if a is not Ellipsis]
        return ("lists" if plural else "a list") + (f" of {type_text(inner[0], True)}" if inner else "")
    if origin is dict:
        return ("tables" if plural else "a table") + (f" of {type_text(args[1], True)}" if len(args) == 2 else "")
    if ann in _NAMES:
        return _NAMES[ann][1 if plural else 0]
    return getattr(ann, "__name__", str(ann))


def range_text(key: str) -> str:
    b = RANGES.get(key)
    if not b:
        return ""
    lo = [f"{'>=' if k == 'ge' else '>'} {v:g}" for k, v in b.items() if k in ("ge", "gt")]
    hi = [f"{'<=' if k == 'le' else '<'} {v:g}" for k, v in b.items() if k in ("le", "lt")]
    if lo and hi:
        left = "[" if "ge" in b else "("
        right = "]" if "le" in b else ")"
        return f"in {left}{b.get('ge', b.get('gt')):g}, {b.get('le', b.get('lt')):g}{right}"
    return " and ".join(lo + hi)


def allowed_text(key: str, ann: Any) -> str:
    t = type_text(ann) if ann is not None else "a value"
    r = range_text(key)
    return f"{t} {r}".strip() if r else t


def _numbers(value: Any) -> list[Any]:
    if isinstance(value, bool) or value is None:
        return []
    if isinstance(value, (int, float)):
        return [value]
    if isinstance(value, (list, tuple)):
        return [x for v in value for x in _numbers(v)]
    if isinstance(value, dict):
        return [x for v in value.values() for x in _numbers(v)]
    return []


def check_value(key: str, value: Any, ann: Any) -> None:
    """Raise :class:`ValueError` (the reason) when ``value`` does not fit ``ann`` or the range of ``key``."""
    if ann is not None and ann is not inspect.Parameter.empty:
        ad = _adapter(ann)
        if ad is not None:
            try:
                ad.validate_python(value)
            except ValidationError as e:
                lax = _adapter(ann, strict=False) if isinstance(value, str) and _mentions_path(ann) else None
                try:
                    if lax is None:
                        raise e
                    lax.validate_python(value)
                except ValidationError:
                    errs = e.errors()
                    raise _Problem(errs[0]["msg"] if len(errs) == 1 else "wrong type") from None
    if key in RANGES:
        for x in _numbers(value):
            try:
                _range_adapter(key).validate_python(x)
            except ValidationError as e:
                msg = e.errors()[0]["msg"]
                raise _Problem(msg if x == value else f"{json.dumps(x)}: {msg}") from None


def _shown(value: Any) -> str:
    try:
        return json.dumps(value, default=str)
    except (TypeError, ValueError):
        return repr(value)


def check_table(path: Path, table: str, items: dict[str, Any], fn: Callable | None = None,
                types_: dict[str, Any] | None = None, origin: dict[str, str] | None = None) -> None:
    """Check every value of one config table against ``fn``'s annotations (or ``types_``) and :data:`RANGES`.

    Raises ``ConfigError`` naming file, table, key, value and what is allowed;
    ``origin`` maps a key to the ``--set`` item that gave it (named too).
    """
    from satp.pipeline.runner import ConfigError

    hints = _hints(fn) if fn is not None else dict(types_ or {})
    for key, value in items.items():
        ann = hints.get(key, RUNNER_TYPES.get(key))
        if isinstance(value, dict) and not _takes_table(ann):
            continue  # a sub-table (e.g. [predictor.config]): not this function's keyword value
        try:
            check_value(key, value, ann)
        except _Problem as e:
            via = f" (from --set {origin[key]})" if origin and key in origin else ""
            raise ConfigError(f"{path}: [{table}] {key} = {_shown(value)}{via}: {e}; "
                              f"allowed: {allowed_text(key, ann)}") from None


__all__ = ["RANGES", "TOP_TYPES", "check_table", "check_value", "type_text", "range_text", "allowed_text"]

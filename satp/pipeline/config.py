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

It also owns reading a config: :func:`find_config` (a path or a name in
:data:`PIPELINE_DIR`), ``--set`` overrides (:func:`parse_override`,
:func:`apply_overrides`), the table and key check against the stage functions
(:func:`validate_config`) and :func:`load_config`, which does all of it. It
imports nothing else of :mod:`satp.pipeline` (the stage table, the runner and
``satp status`` import it); the stage functions are imported only by
:func:`validate_config`, by name, when it checks their tables.
"""

from __future__ import annotations

import functools
import importlib
import inspect
import json
import tomllib
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Callable, Literal, Union

from satp.contracts.methods import BASELINE_DIAGNOSTICS

#: The shipped configs (``pipeline/`` of the repository; a copy inside the installed package).
PIPELINE_DIR = Path(__file__).resolve().parent.parent / "_resources" / "pipeline"

#: The baselines a config may name (``[baselines] methods``; one pipeline stage each).
BASELINES = tuple(BASELINE_DIAGNOSTICS)


class ConfigError(ValueError):
    """A pipeline config is invalid; the message names the file and key."""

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
    # evaluate / calibrate ([evaluate] test_sets = "dataset" | "location" | a table NAME = {location = ...}: the
    # test sets every table and the report show one by one; its type is satp.eval.test_sets.Spec, an argument of
    # satp.eval.evaluate.evaluate; calibrate and the report read the sets evaluate wrote, RUN_DIR/test_sets.parquet)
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
    # [run]
    "workers": {"ge": 1},
}

#: Value types of the tables that are no function's keyword arguments.
TOP_TYPES: dict[str, dict[str, Any]] = {
    "run": {"name": str, "seed": int, "device": str, "description": str, "backend": Literal["local", "dask", "ray"],
            "workers": int},
    "ingest": {"sind": str, "interaction": str},
    "baselines": {"methods": list[str]},
    "report": {"title": str},
}

# pydantic ConfigDicts (plain dicts: pydantic itself is imported when a value is checked, not at start-up)
#: Keys the runner reads itself from a function's table (no parameter of the function): their types.
RUNNER_TYPES: dict[str, Any] = {"seeds": list[int]}

_STRICT = {"arbitrary_types_allowed": True, "strict": True}
_LAX = {"arbitrary_types_allowed": True}


class _Problem(ValueError):
    pass


@functools.lru_cache(maxsize=None)
def _adapter(ann: Any, strict: bool = True) -> Any:
    """A pydantic TypeAdapter of ``ann`` (None where pydantic cannot build one)."""
    from pydantic import TypeAdapter

    try:
        return TypeAdapter(ann, config=_STRICT if strict else _LAX)
    except Exception:  # an annotation pydantic cannot build a schema for: the function checks it itself
        return None


@functools.lru_cache(maxsize=None)
def _range_adapter(key: str) -> Any:
    from pydantic import Field, TypeAdapter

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
    from pydantic import ValidationError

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



# --------------------------------------------------------------------------------------
# Reading a config: tables and keys against the stage functions, --set overrides
# --------------------------------------------------------------------------------------
def _allowed(fn: Callable, skip: int) -> set[str] | None:
    """Keyword names ``fn`` accepts after its first ``skip`` positional args (None = any)."""
    sig = inspect.signature(fn)
    params = list(sig.parameters.values())[skip:]
    if any(p.kind == p.VAR_KEYWORD for p in params):
        return None
    return {p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}


def _targets() -> dict[str, tuple[str, str, int]]:
    """Config table -> (module, function, positional args the pipeline supplies)."""
    return {
        "synth.sind": ("satp.data.synth", "synth_sind", 1),
        "synth.interaction": ("satp.data.synth", "synth_interaction", 1),
        "resample": ("satp.data.resample", "resample", 1),
        "windows": ("satp.data.windows", "build_windows", 1),
        "predictor": ("satp.stages.predictor", "train_predictor", 2),
        "sa": ("satp.stages.sa", "train_sa", 1),
        "sa.variants": ("satp.stages.sa", "train_sa", 1),
        "joint": ("satp.stages.joint", "train_joint", 2),
        **{f"baselines.{b}": ("satp.stages.baselines", "train_baseline", 3) for b in BASELINES},
        "floors": ("satp.stages.floors", "run_floors", 1),
        "evaluate": ("satp.eval.evaluate", "evaluate", 1),
        "calibrate": ("satp.eval.calibrate", "calibrate", 1),
        "bench": ("satp.eval.bench", "bench_inference", 1),
        "replay": ("satp.online.replay", "replay", 2),
    }


_TOP = {
    "run": {"name", "seed", "device", "description", "backend", "workers"},
    "synth": {"sind", "interaction"},
    "ingest": {"sind", "interaction"},
    "baselines": {"methods", *BASELINES},
    "report": {"title"},
    "predictors": None,  # [predictors.NAME] tables: satp.pipeline.predictors.check_predictors
}
_EXTRA = {"windows": {"splits"}, "sa": {"variants", "seeds"}, "joint": {"seeds"}, "replay": {"record"},
          **{f"baselines.{b}": {"seeds"} for b in BASELINES}}


def _check_keys(path: Path, where: str, got: dict, allowed: set[str] | None) -> None:
    if allowed is None:
        return
    unknown = sorted(set(got) - allowed)
    if unknown:
        raise ConfigError(f"{path}: [{where}] unknown key(s) {unknown}; allowed: {sorted(allowed)}")


def validate_config(path: Path, cfg: dict, origin: dict[str, dict[str, str]] | None = None) -> None:
    """Raise :class:`ConfigError` for unknown tables or keys (checked against the stage functions) and for
    values of the wrong type or out of range (:mod:`satp.pipeline.config`: each value against its function's
    annotation and ``RANGES``). ``origin``: table -> key -> the ``--set`` item that gave the value."""
    origin = origin or {}

    known_tables = set(_TOP) | {"resample", "windows", "predictor", "cache", "sa", "floors", "joint", "evaluate", "calibrate",
                                   "bench", "replay"}
    _check_keys(path, "<top level>", cfg, known_tables)
    for table, keys in _TOP.items():
        if table in cfg:
            if not isinstance(cfg[table], dict):
                raise ConfigError(f"{path}: [{table}] must be a table")
            _check_keys(path, table, cfg[table], keys)
            check_table(path, table, {k: v for k, v in cfg[table].items() if k in TOP_TYPES.get(table, {})},
                        types_=TOP_TYPES.get(table), origin=origin.get(table))
    if "predictors" in cfg:
        from satp.pipeline.predictors import check_predictors

        try:
            check_predictors(str(path), cfg["predictors"])
        except ValueError as e:
            raise ConfigError(str(e)) from None
    bl = cfg.get("baselines", {}).get("methods", [])
    bad = sorted(set(bl) - set(BASELINE_DIAGNOSTICS))
    if bad:
        raise ConfigError(f"{path}: [baselines] methods: unknown {bad}; allowed: {sorted(BASELINE_DIAGNOSTICS)}")
    for dotted, (mod, fn, skip) in _targets().items():
        parts = dotted.split(".")
        node: Any = cfg
        for p in parts:
            node = node.get(p) if isinstance(node, dict) else None
            if node is None:
                break
        if node is None:
            continue
        try:
            target = getattr(importlib.import_module(mod), fn)
            allowed = _allowed(target, skip)
        except (ImportError, AttributeError) as e:
            raise ConfigError(f"{path}: [{dotted}] needs {mod}.{fn}, which is not available: {e}") from e
        if allowed is not None:
            # name_seed is how the stage passes one entry of ``seeds`` (the config's form of it), not a key
            allowed = allowed - {"device", "name_seed"} | _EXTRA.get(dotted, set())
        items = node if isinstance(node, list) else [node]
        for i, item in enumerate(items):
            if not isinstance(item, dict):
                raise ConfigError(f"{path}: [{dotted}] must be a table")
            sub = {k: v for k, v in item.items() if not (isinstance(v, dict) and k not in _EXTRA.get(dotted, ()))}
            if dotted == "sa":
                sub.pop("variants", None)
            _check_keys(path, dotted, sub, allowed)
            check_table(path, f"{dotted}[{i}]" if isinstance(node, list) else dotted,
                        {k: v for k, v in item.items() if not (dotted == "sa" and k == "variants")}, fn=target,
                        origin=origin.get(dotted))
    if "test_sets" in cfg.get("evaluate", {}):  # the filters of named sets: satp.eval.test_sets.check_spec
        from satp.eval.test_sets import check_spec

        try:
            check_spec(cfg["evaluate"]["test_sets"])
        except ValueError as e:
            raise ConfigError(f"{path}: [evaluate] {e}") from None


def parse_override(item: str) -> tuple[list[str], Any]:
    """``"table.key=value"`` -> (["table", "key"], value).

    The value is read as a TOML value (``50``, ``0.5``, ``true``, ``"text"``,
    ``[1, 2]``, ``{ a = 1 }``); anything that is not valid TOML is taken as a
    plain string, so a path needs no quotes (``ingest.sind=/data/SinD``).
    """
    key, sep, raw = item.partition("=")
    parts = [p.strip() for p in key.split(".")]
    if not sep or not all(parts):
        raise ConfigError(f"--set {item!r}: expected TABLE.KEY=VALUE, e.g. predictor.epochs=50")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return parts, value


def apply_overrides(cfg: dict, overrides: list[str] | tuple[str, ...]) -> dict:
    """A copy of ``cfg`` with every ``--set TABLE.KEY=VALUE`` applied (validated afterwards like the file)."""
    import copy

    out = copy.deepcopy(cfg)
    for item in overrides:
        parts, value = parse_override(item)
        node = out
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {item!r}: [{p}] is not a table")
            node = nxt
        node[parts[-1]] = value
    return out


def find_config(path: str | Path) -> Path:
    """The config file ``path`` names: the path itself, else ``pipeline/<path>`` or ``pipeline/<path>.toml``."""
    path = Path(path)
    if not path.exists() and (PIPELINE_DIR / path).exists():
        path = PIPELINE_DIR / path
    if not path.exists() and (PIPELINE_DIR / f"{path}.toml").exists():
        path = PIPELINE_DIR / f"{path}.toml"
    if not path.exists():
        raise ConfigError(f"{path}: no such pipeline config")
    return path


def read_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> tuple[Path, dict, dict[str, dict[str, str]]]:
    """Read a pipeline TOML file and apply ``--set`` overrides, without checking it against the stage functions.

    Returns (the file :func:`find_config` found, the config, origin: table -> key -> the ``--set`` item that
    gave it). ``satp status`` reads a config this way (checking the values would import every stage
    function, torch included, to read its signature); :func:`load_config` checks it too.
    """
    path = find_config(path)
    try:
        cfg = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML: {e}") from e
    origin: dict[str, dict[str, str]] = {}
    if overrides:
        cfg = apply_overrides(cfg, overrides)
        for item in overrides:
            parts, _ = parse_override(item)
            origin.setdefault(".".join(parts[:-1]), {})[parts[-1]] = item
    return path, cfg, origin


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> dict:
    """Read and validate a pipeline TOML file (plus ``--set`` overrides); a bare name is looked up in ``pipeline/``."""
    path, cfg, origin = read_config(path, overrides)
    validate_config(path, cfg, origin)
    return cfg


__all__ = ["RANGES", "TOP_TYPES", "PIPELINE_DIR", "BASELINES", "ConfigError", "find_config", "load_config",
           "read_config", "validate_config", "parse_override", "apply_overrides", "check_table", "check_value", "type_text",
           "range_text", "allowed_text"]

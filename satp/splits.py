"""Train / val / test splits by record, never by sample (Sec. IV-A).

A :class:`SplitSpec` assigns every ``(dataset, record)`` one split:

1. an explicit ``records`` mapping ``{record: split}`` (key ``record`` or
   ``"dataset/record"``) wins;
2. datasets listed in ``test_only`` (e.g. ``["interaction"]``, the paper's
   distribution-shift set VA) go wholly to ``test``;
3. every other dataset's records are sorted by id and cut in order into
   train, val, test with the rounded ``fractions`` (per dataset or global).
   The default 0.6 / 0.1 / 0.3 gives the paper's SinD split for 23 records:
   16 train+val (14 + 2) and 7 test.

Because whole records are assigned, no sample of a record can leak into
another split. A file (``--splits FILE``) is TOML or JSON, e.g.::

    test_only = ["interaction"]
    [fractions]            # or [fractions.sind] per dataset
    train = 0.6
    val = 0.1
    test = 0.3
    [records]
    "8_2_1" = "test"
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

SPLITS = ("train", "val", "test")
DEFAULT_FRACTIONS = {"train": 0.6, "val": 0.1, "test": 0.3}


def _check_fractions(fr: dict[str, float], where: str) -> dict[str, float]:
    bad = set(fr) - set(SPLITS)
    if bad:
        raise ValueError(f"{where}: unknown split name(s) {sorted(bad)}; expected {list(SPLITS)}")
    out = {s: float(fr.get(s, 0.0)) for s in SPLITS}
    if any(v < 0 for v in out.values()) or abs(sum(out.values()) - 1.0) > 1e-6:
        raise ValueError(f"{where}: fractions must be >= 0 and sum to 1, got {out}")
    return out


@dataclass(frozen=True)
class SplitSpec:
    """Record-level split rule.

    Attributes:
        records: explicit ``{record or "dataset/record": split}``; overrides the rule.
        fractions: ``{train, val, test}`` fractions for every dataset, or
            ``{dataset: {train, val, test}}`` per dataset (missing datasets use
            :data:`DEFAULT_FRACTIONS`).
        test_only: datasets whose records are all ``test``.
    """

    records: dict[str, str] = field(default_factory=dict)
    fractions: dict[str, Any] = field(default_factory=lambda: dict(DEFAULT_FRACTIONS))
    test_only: tuple[str, ...] = ("interaction",)

    def __post_init__(self):
        for k, v in self.records.items():
            if v not in SPLITS:
                raise ValueError(f"splits.records[{k!r}] = {v!r}: split must be one of {list(SPLITS)}")
        object.__setattr__(self, "test_only", tuple(self.test_only))

    @classmethod
    def from_obj(cls, obj: SplitSpec | dict | str | Path | None) -> SplitSpec:
        """A spec from a SplitSpec, a dict (keys records/fractions/test_only), a file, or None (defaults)."""
        if obj is None:
            return cls()
        if isinstance(obj, SplitSpec):
            return obj
        if isinstance(obj, (str, Path)):
            return cls.from_file(obj)
        unknown = set(obj) - {"records", "fractions", "test_only"}
        if unknown:
            raise ValueError(f"splits: unknown key(s) {sorted(unknown)}; expected records, fractions, test_only")
        kw: dict[str, Any] = {}
        if "records" in obj:
            kw["records"] = {str(k): str(v) for k, v in obj["records"].items()}
        if "fractions" in obj:
            kw["fractions"] = dict(obj["fractions"])
        if "test_only" in obj:
            kw["test_only"] = tuple(obj["test_only"])
        return cls(**kw)

    @classmethod
    def from_file(cls, path: str | Path) -> SplitSpec:
        """Read a TOML (``.toml``) or JSON file."""
        path = Path(path)
        text = path.read_text()
        try:
            obj = tomllib.loads(text) if path.suffix.lower() == ".toml" else json.loads(text)
        except (tomllib.TOMLDecodeError, ValueError) as e:
            raise ValueError(f"{path}: cannot parse split config: {e}") from e
        try:
            return cls.from_obj(obj)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from e

    def fractions_for(self, dataset: str) -> dict[str, float]:
        fr = self.fractions
        if fr and all(isinstance(v, dict) for v in fr.values()):
            return _check_fractions(fr.get(dataset, DEFAULT_FRACTIONS), f"splits.fractions.{dataset}")
        return _check_fractions(fr, "splits.fractions")

    def assign(self, records: Iterable[tuple[str, str]]) -> dict[tuple[str, str], str]:
        """Map each ``(dataset, record)`` to its split (deterministic)."""
        records = sorted(set(records))
        out: dict[tuple[str, str], str] = {}
        by_ds: dict[str, list[str]] = {}
        for ds, rec in records:
            explicit = self.records.get(f"{ds}/{rec}", self.records.get(rec))
            if explicit is not None:
                out[(ds, rec)] = explicit
            elif ds in self.test_only:
                out[(ds, rec)] = "test"
            else:
                by_ds.setdefault(ds, []).append(rec)
        for ds, recs in by_ds.items():
            fr = self.fractions_for(ds)
            n = len(recs)
            n_test = int(round(fr["test"] * n))
            n_val = min(int(round(fr["val"] * n)), n - n_test)
            n_train = n - n_test - n_val
            for i, rec in enumerate(recs):
                out[(ds, rec)] = "train" if i < n_train else ("val" if i < n_train + n_val else "test")
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"records": dict(self.records), "fractions": self.fractions, "test_only": list(self.test_only)}

"""The verdict keeps the hybrid (floor_gbt + a learned residual, ``-resid-gbt``) apart from the pure learned
modules: "does a learned module beat the strongest floor" is answered by the pure ones only, the hybrid gets
its own item, and the headline table names it and its kind."""

from __future__ import annotations

import polars as pl

from satp.report.data import HYBRID_DISPLAY
from satp.report.results import Headline, is_hybrid, is_learned_sa, over_seeds, with_seed_columns
from satp.report.verdict import headline_tables, verdict_items

HYB = "full-mlp-distance-agent-kin-resid-gbt"


def _headline(hybrid_sas: float) -> Headline:
    rows = [("sa", "full-mlp-distance-agent-kin-nograph", 0.70), ("sa", "concat-lstm-distance", 0.50),
            ("floor_gbt", "default", 0.80), ("floor_speed", "default", 0.40)]
    rows += [("sa", f"{HYB}-seed{k}", hybrid_sas + 0.01 * k) for k in range(3)]
    df = pl.DataFrame({"method": [r[0] for r in rows for _ in ("ade", "fde")],
                       "variant": [r[1] for r in rows for _ in ("ade", "fde")],
                       "dataset": "sind", "split": "test", "error_kind": ["ade", "fde"] * len(rows),
                       "sas": [r[2] for r in rows for _ in ("ade", "fde")]})
    return Headline(sas=over_seeds(with_seed_columns(df), "sas"), trajectories=None, budgets=None, coverage=None,
                    alpha=None)


def test_roles():
    assert is_hybrid("sa", HYB) and not is_learned_sa("sa", HYB)
    assert is_learned_sa("sa", "full-mlp-distance-agent-kin") and is_learned_sa("mu_nmap", "default")
    assert not is_hybrid("floor_gbt", "default") and not is_hybrid("sa", None)


def test_a_hybrid_above_the_floor_is_not_a_learned_module_beating_it():
    items = [t for t, _ in verdict_items(_headline(0.85))]
    ade = [t for t in items if t.startswith("SinD (test), SAS ADE")]
    assert len(ade) == 2
    learned, hybrid = ade
    assert "best learned self-awareness method Ours (self-awareness) [full-mlp-distance-agent-kin-nograph] 0.700" \
        in learned and "it does not beat the floor (one seed)" in learned
    assert HYB not in learned
    assert hybrid.startswith("SinD (test), SAS ADE, hybrid (floor_gbt's estimate plus a learned correction; not "
                             "counted as a learned module above): best " + HYBRID_DISPLAY + f" [{HYB}] 0.860 "
                             "[0.850-0.870] (3 seeds); strongest floor 0.800 (one seed): it beats the floor "
                             "(established: no seed overlaps, by more than the bootstrap half-interval).")


def test_headline_table_names_the_hybrid_and_its_kind():
    sas = [t for t in headline_tables(_headline(0.79)) if t.anchor == "headline-sas"][0]
    row = [r for r in sas.rows if HYB in r[0]][0]
    assert row[0] == f"{HYBRID_DISPLAY} [{HYB}]" and row[1] == "hybrid (floor_gbt + learned residual)"
    assert row[2] == "0.800 [0.790-0.810]"
    kinds = {r[0]: r[1] for r in sas.rows}
    assert kinds["Ours (self-awareness) [full-mlp-distance-agent-kin-nograph]"] == "learned"


def test_no_hybrid_no_hybrid_item():
    h = _headline(0.85)
    h.sas = h.sas.filter(~pl.col("base").str.contains("resid"))
    assert not any("hybrid" in t for t, _ in verdict_items(h))

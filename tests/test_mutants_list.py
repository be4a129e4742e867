"""`make mutants` stays runnable: every planted bug's snippet occurs exactly once in its file, and every test
file it names exists (tools/mutants.py stops with exit 2 before running anything otherwise)."""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_the_planted_bugs_list_matches_the_code():
    sys.path.insert(0, str(REPO / "tools"))
    try:
        import mutants
    finally:
        sys.path.pop(0)
    assert mutants.check_list(REPO, mutants.MUTANTS) == []
    assert len(mutants.MUTANTS) >= 50
    for name, _, _, _, tests in mutants.MUTANTS:
        assert tests and all((REPO / t.split("::")[0]).exists() for t in tests), name

"""The test tree itself: pytest imports test modules by basename (rootdir mode, no
packages), so two files of one name in different folders stop the whole run at
collection, which a run of one folder never shows."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

TESTS = Path(__file__).resolve().parents[1]


def test_test_module_basenames_are_unique() -> None:
    names = Counter(p.name for p in TESTS.rglob("test_*.py"))
    assert names, f"no test modules under {TESTS}"
    twice = sorted(n for n, k in names.items() if k > 1)
    assert not twice, f"test modules with the same basename: {twice}"

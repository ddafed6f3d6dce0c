"""Every failing example the config fuzzer found (tests/test_fuzz_config.py), pinned.

Each was an exception out of ``main()`` (a traceback) before its fix; now each answers
cleanly: success, or exit 2 with one ``error:`` line per problem and nothing left behind.
"""

from __future__ import annotations

import pytest
from test_fuzz_config import check_mutant

FOUND = [
    # A negated vertex repeated its neighbour: a zero-length edge, ZeroDivisionError in the
    # config's own distance check (now: "no repeated vertex").
    (0, ("scene", "obstacles", 2, "vertices", 0, 0), "negate", None),
]


@pytest.mark.parametrize("mutant", FOUND, ids=[f"{m[2]}-{'.'.join(map(str, m[1]))}" for m in FOUND])
def test_found_example_answers_cleanly(mutant):
    check_mutant(*mutant)

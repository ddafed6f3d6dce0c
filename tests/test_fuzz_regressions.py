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
    # An unknown render.effects key (a free-form mapping, checked when the renderer is
    # built): simulate built the renderer after its progress bar had appeared.
    (1, ("render", "effects"), "unknown", "k" * 5000),
]


@pytest.mark.parametrize("mutant", FOUND, ids=[f"{m[2]}-{'.'.join(map(str, m[1]))}" for m in FOUND])
def test_found_example_answers_cleanly(mutant):
    check_mutant(*mutant)


def test_a_colour_channel_is_0_to_255(tmp_path):
    """Seen in the fuzzer's log (a valid run, not a failure): a negated channel was accepted
    and wrapped around in the uint8 image."""
    from percopt_cli.core.config import load_config
    from percopt_cli.core.errors import ConfigError

    with pytest.raises(ConfigError, match=r"render.vehicle_color\[2\]: must be >= 0 \(got -30\)"):
        load_config(None, ["render.vehicle_color=[220, 30, -30]"])

"""Config fuzzing: mutants of the shipped configs through `config show`, `simulate` and `gen-data`.

Each mutant (one mutation of configs/roundabout.yaml or configs/paper.yaml, resolved and
made tiny: wrong types, signs, NaN and inf, empty and huge lists, huge integers, unknown
and deleted keys, control characters, very long strings) must either succeed or exit 2
with one ``error:`` line per problem: never an exception out of ``main()`` (a
traceback), never exit 1 from one, and never anything left behind but the outputs of a
success. 300 mutants in ``make test`` (hypothesis, derandomized: the same mutants every
run); ``PERCOPT_FUZZ_EXAMPLES=3000`` for a long run. Failing examples found so far are
pinned in tests/test_fuzz_regressions.py.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import yaml
from fuzz_harness import (
    SHIPPED,
    TINY,
    UNKNOWN_KEYS,
    VALUES,
    base_config,
    clean_failure,
    leftovers,
    mutate,
    nodes,
    run_cli,
    to_yaml,
)
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

EXAMPLES = int(os.environ.get("PERCOPT_FUZZ_EXAMPLES", "300"))
BASES = [base_config(p) for p in SHIPPED]
NODES = [nodes(b) for b in BASES]
RUN_FILES = {"run.mcap", "summary.json", "trajectory.png", "error.png"}
SIZE_PATHS = {("simulation",) + (k,) for k in TINY["simulation"]} | {("camera", "size")}


def keeps_sizes(path: tuple, op: str, arg) -> bool:
    """Mutations may not put the default sizes back (600 samples of 64-px images, which is
    not tiny): at a size key or above one, no deletion, and no replacement by a mapping."""
    above = any(p[: len(path)] == path for p in SIZE_PATHS)
    if not above or path in SIZE_PATHS and op != "delete":
        return True
    return op in ("unknown", "huge", "negate") or (op == "replace" and not isinstance(arg, dict))


@st.composite
def mutants(draw):
    b = draw(st.integers(0, len(BASES) - 1))
    op = draw(st.sampled_from(["replace"] * 6 + ["negate", "negate", "delete", "delete", "unknown", "empty",
                                                "huge"]))
    arg = draw({"replace": st.sampled_from(VALUES), "unknown": st.sampled_from(UNKNOWN_KEYS),
                "huge": st.sampled_from([2000, 3])}.get(op, st.none()))
    path = draw(st.sampled_from(NODES[b]).filter(lambda p: keeps_sizes(p, op, arg)))
    return b, path, op, arg


STATS = {"mutants": 0, "clean": 0, "show_ok": 0, "runs": 0, "cached": 0}
_SEEN: dict[str, str] = {}


def check_mutant(b: int, path: tuple, op: str, arg) -> None:
    """Run the three commands on one mutant; assert each answered cleanly."""
    STATS["mutants"] += 1
    text = to_yaml(mutate(BASES[b], path, op, arg))
    label = f"{SHIPPED[b].name} {op} {path} {str(arg)[:40]!r}"
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        cfg = d / "c.yaml"
        cfg.write_text(text)
        show = run_cli("config", "show", cfg)
        assert show.exception is None, (label, show.exception)
        if show.code == 0:
            assert not show.stderr.strip(), (label, show.stderr)
            resolved = yaml.safe_load(show.stdout)
            assert isinstance(resolved, dict), label
            STATS["show_ok"] += 1
        else:
            assert not clean_failure(show), (label, clean_failure(show), show.stderr[-500:])
        key = hashlib.sha256(show.stdout.encode()).hexdigest() if show.code == 0 else None
        if key is not None and key in _SEEN:
            STATS["cached"] += 1  # the same resolved config ran already: same code path, same bytes
            STATS["clean"] += 1
            return
        sim = run_cli("simulate", cfg, "--out", d / "run", "--threads", "1")
        gen = run_cli("gen-data", cfg, "--out", d / "data", "--n", "3", "--workers", "1", "--threads", "1")
        for o in (sim, gen):
            assert o.exception is None, (label, o.args[0], repr(o.exception))
        if show.code != 0:
            # The config is validated once, in the same way, whatever the command.
            for o in (sim, gen):
                assert not clean_failure(o), (label, o.args[0], clean_failure(o))
                assert o.stderr == show.stderr, (label, o.args[0], o.stderr[-300:], show.stderr[-300:])
            assert leftovers(d, {"c.yaml"}) == [], (label, leftovers(d, {"c.yaml"}))
        else:
            STATS["runs"] += 1
            _SEEN[key] = label
            _check_run(label, d, sim, gen)
    STATS["clean"] += 1


def _check_run(label: str, d: Path, sim, gen) -> None:
    expect = {"c.yaml"}
    if sim.code in (0, 1):
        lines = [ln for ln in sim.stderr.splitlines() if ln.startswith(("error:", "verdict:"))]
        assert sim.code == 0 or (lines and all(ln.startswith("verdict:") for ln in lines)), (label, sim.stderr)
        assert {p.name for p in (d / "run").iterdir()} == RUN_FILES, label
        expect.add("run")
    else:
        assert not clean_failure(sim), (label, clean_failure(sim), sim.stderr[-500:])
    if gen.code == 0:
        assert (d / "data" / "manifest.json").is_file(), label
        expect.add("data")
    else:
        assert not clean_failure(gen), (label, clean_failure(gen), gen.stderr[-500:])
    assert leftovers(d, expect) == [], (label, leftovers(d, expect))


# No shrinking: a mutant is one mutation already, and shrinking reruns the commands for minutes.
@settings(max_examples=EXAMPLES, derandomize=True, deadline=None, database=None, print_blob=True,
          suppress_health_check=list(HealthCheck), phases=[Phase.explicit, Phase.generate])
@given(mutants())
def test_every_mutant_of_the_shipped_configs_answers_cleanly(m):
    check_mutant(*m)


def test_the_fuzzer_tried_what_it_says():
    """After the fuzzing test (same module, run in order): the counts docs/reliability.md quotes."""
    if STATS["mutants"] == 0:
        return  # the fuzzing test was deselected
    assert STATS["mutants"] >= EXAMPLES and STATS["clean"] == STATS["mutants"]
    assert STATS["runs"] >= 3  # valid mutants really ran simulate and gen-data
    print(f"\nfuzz: {STATS}")

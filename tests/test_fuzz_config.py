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


# ------------------------------------------------------------------ YAML structure (issue 33)

from percopt_cli.core.yamlio import MAX_BYTES, MAX_DEPTH, MAX_NODES  # noqa: E402

STRUCTURE_EXAMPLES = int(os.environ.get("PERCOPT_FUZZ_STRUCTURE_EXAMPLES", "200"))
TEXTS = [to_yaml(b).splitlines() for b in BASES]


@st.composite
def structures(draw):
    """A shipped config's text with one structural mutation, and what its answer must say
    (None: any clean answer). Aliases ("billion laughs"), nesting, duplicate keys at the top
    or inside a section, huge strings and integers."""
    b = draw(st.integers(0, len(BASES) - 1))
    lines = list(TEXTS[b])
    op = draw(st.sampled_from(["laughs", "nest", "dup", "dup_inner", "huge_str", "huge_int"]))
    if op == "laughs":
        levels, width = draw(st.integers(1, 9)), draw(st.integers(2, 10))
        lines.append(f"_l0: &l0 [{', '.join(['lol'] * width)}]")
        lines += [f"_l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * width)}]" for i in range(1, levels + 1)]
        total = width ** (levels + 1)
        expect = "its aliases expand to more than" if total > MAX_NODES else (None if total > MAX_NODES / 20
                                                                              else "unknown key")
    elif op == "nest":
        depth = draw(st.integers(1, 1200))
        i = next(k for k, ln in enumerate(lines) if ln.startswith("seed:"))
        lines[i] = "seed: " + "[" * depth + "0" + "]" * depth
        # past libyaml's own limit (1000) its parser says "exceeded maximum nesting depth"
        expect = "nest" if depth + 1 > MAX_DEPTH else None
    elif op == "dup":
        tops = [k for k, ln in enumerate(lines) if ln and not ln.startswith((" ", "-")) and ln.endswith(":") is False]
        i = draw(st.sampled_from(tops))
        key = lines[i].split(":")[0]
        lines.append(lines[i])
        expect = f"c.yaml:{len(lines)}: duplicate key {key} (first at line {i + 1}); keep one"
    elif op == "dup_inner":
        inner = [k for k, ln in enumerate(lines) if ln.startswith("  ") and not ln.startswith("   ")
                 and not ln.lstrip().startswith("-") and not ln.endswith(":")]
        i = draw(st.sampled_from(inner))
        key = lines[i].strip().split(":")[0]
        lines.insert(i + 1, lines[i])
        expect = f"c.yaml:{i + 2}: duplicate key {key} (first at line {i + 1}); keep one"
    elif op == "huge_str":
        n = draw(st.sampled_from([1_000, 100_000, MAX_BYTES + 1]))
        lines[0] = "name: " + "x" * n
        expect = f"is larger than {MAX_BYTES // 2**20} MiB" if n > MAX_BYTES else None
    else:
        digits = draw(st.sampled_from([10, 4301, 100_000]))
        i = next(k for k, ln in enumerate(lines) if ln.startswith("seed:"))
        lines[i] = "seed: " + "7" * digits
        expect = "an integer has more than 4300 digits" if digits > 4300 else None
    return op, "\n".join(lines) + "\n", expect


STRUCT_STATS: dict[str, int] = {}


@settings(max_examples=STRUCTURE_EXAMPLES, derandomize=True, deadline=None, database=None, print_blob=True,
          suppress_health_check=list(HealthCheck), phases=[Phase.explicit, Phase.generate])
@given(structures())
def test_every_structural_mutant_is_read_within_bounds_and_answered_cleanly(m):
    op, text, expect = m
    with tempfile.TemporaryDirectory() as d:
        cfg = Path(d) / "c.yaml"
        cfg.write_text(text)
        show = run_cli("config", "show", cfg)
    assert show.exception is None, (op, repr(show.exception))
    if show.code != 0:
        assert not clean_failure(show), (op, clean_failure(show), show.stderr[-300:])
    if expect is not None:
        assert show.code == 2 and expect in show.stderr, (op, expect, show.stderr[-300:])
    STRUCT_STATS[op] = STRUCT_STATS.get(op, 0) + 1


def test_the_structure_fuzzer_tried_every_kind():
    if not STRUCT_STATS:
        return  # deselected
    assert set(STRUCT_STATS) == {"laughs", "nest", "dup", "dup_inner", "huge_str", "huge_int"}, STRUCT_STATS
    assert sum(STRUCT_STATS.values()) >= STRUCTURE_EXAMPLES

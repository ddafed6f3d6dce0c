"""Reading YAML within bounds: size, nesting, alias expansion, duplicate keys (issue 33, items 2 and 4)."""

from __future__ import annotations

from pathlib import Path

import pytest

from percopt_cli.core.errors import ConfigError
from percopt_cli.core.yamlio import MAX_BYTES, MAX_DEPTH, MAX_NODES, read_yaml

ROOT = Path(__file__).resolve().parents[1]


def laughs(levels: int) -> str:
    """The "billion laughs" document of the issue: 9 items per level, ``levels`` levels of aliases."""
    out = ["a0: &a0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    out += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, levels + 1)]
    return "\n".join(out) + "\n"


@pytest.mark.parametrize("levels", [7, 9])
def test_billion_laughs_is_refused_before_it_expands(levels, tmp_path):
    f = tmp_path / "lol.yaml"
    f.write_text(laughs(levels))
    assert len(f.read_bytes()) < 700
    with pytest.raises(ConfigError, match=rf"lol.yaml:\d+: its aliases expand to more than {MAX_NODES:,} values"):
        read_yaml(f)


def test_aliases_within_the_limit_are_read_and_shared(tmp_path):
    f = tmp_path / "ok.yaml"
    f.write_text(laughs(2))  # 9^3 = 729 leaves
    data, lines = read_yaml(f)
    assert len(data["a2"]) == 9 and data["a2"][0] == data["a1"] and data["a1"][0] == ["lol"] * 9
    assert lines[("a2",)] == 3


def test_a_self_referring_alias_is_one_line(tmp_path):
    f = tmp_path / "rec.yaml"
    f.write_text("a: &x [1, *x]\n")
    with pytest.raises(ConfigError, match="rec.yaml:1: an alias refers to the node that contains it"):
        read_yaml(f)


@pytest.mark.parametrize("depth, why", [(MAX_DEPTH, None), (MAX_DEPTH + 1, f"nested more than {MAX_DEPTH} levels"),
                                        (990, f"nested more than {MAX_DEPTH} levels"),
                                        (5000, "nest")])
def test_nesting_is_limited_without_recursion(depth, why, tmp_path):
    f = tmp_path / "deep.yaml"
    f.write_text("a: " + "[" * (depth - 1) + "0" + "]" * (depth - 1) + "\n")  # the top mapping is one level
    if why is None:
        data, _ = read_yaml(f)
        v = data["a"]
        for _ in range(depth - 1):
            v = v[0]
        assert v == 0
    else:
        with pytest.raises(ConfigError, match=why):
            read_yaml(f)


def test_a_duplicate_key_names_both_lines(tmp_path):
    f = tmp_path / "dup.yaml"
    f.write_text("name: x\nseed: 1\nsimulation:\n  tau: 0.1\n  tau: 0.2\nseed: 2\n")
    with pytest.raises(ConfigError) as e:
        read_yaml(f)
    assert e.value.problems == (f"{f}:5: duplicate key tau (first at line 4); keep one",)
    f.write_text("name: x\nseed: 1\nseed: 2\n")
    with pytest.raises(ConfigError, match=r"dup.yaml:3: duplicate key seed \(first at line 2\)"):
        read_yaml(f)


def test_merge_keys_are_not_duplicates(tmp_path):
    f = tmp_path / "merge.yaml"
    f.write_text("base: &b {tau: 0.1, horizon: 3}\nsim:\n  <<: *b\n  tau: 0.2\n")
    data, _ = read_yaml(f)
    assert data["sim"] == {"tau": 0.2, "horizon": 3}


def test_size_is_capped_and_dev_zero_ends(tmp_path):
    f = tmp_path / "big.yaml"
    f.write_text("name: " + "x" * MAX_BYTES + "\n")
    with pytest.raises(ConfigError, match="big.yaml: is larger than 4 MiB, not a config file"):
        read_yaml(f)
    with pytest.raises(ConfigError, match="/dev/zero: is larger than 4 MiB"):
        read_yaml(Path("/dev/zero"))


def test_a_5000_digit_integer_is_one_line(tmp_path):
    f = tmp_path / "int.yaml"
    f.write_text("seed: " + "9" * 5000 + "\n")
    with pytest.raises(ConfigError, match="int.yaml: a value cannot be read \\(an integer has more than 4300 digits\\)"):
        read_yaml(f)


def test_every_shipped_config_reads(tmp_path):
    files = sorted(ROOT.glob("configs/**/*.yaml"))
    assert len(files) >= 3
    for f in files:
        read_yaml(f)  # no duplicate keys, no over-deep nesting in what we ship


def test_keys_of_different_types_are_not_duplicates(tmp_path):
    f = tmp_path / "types.yaml"
    f.write_text('m:\n  1: int\n  "1": str\n')
    data, _ = read_yaml(f)
    assert data["m"] == {1: "int", "1": "str"}

"""The issue-33 examples refused at the command line: one line, exit 2, nothing written.

(The files' own rules are tested where they live: test_yamlio, test_model_files,
test_manifest, test_import_data, test_overlap, test_exits; how fast and how small each
refusal is, benchmarks/bench_refuse.py.)"""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from percopt_cli.cli.main import app

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "roundabout.yaml"


def refused(args, tmp_path, *texts):
    res = CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.exit_code == 2 and lines and all(ln.startswith("error: ") for ln in lines), res.stderr[-500:]
    for t in texts:
        assert any(t in ln for ln in lines), (t, lines)
    assert [p.name for p in tmp_path.iterdir() if p.name not in ("c.yaml",)] == []
    return lines


@pytest.mark.parametrize("k", ["1000000000000", "100000000"])
def test_bounds_k_past_the_limit_is_refused_before_any_array(k, tmp_path):
    refused(["bounds", CONFIG, "--derive", "--k", k, "--out", tmp_path / "b"], tmp_path,
            f"--k {int(k):,}: at most 100,000 samples of the bound sequence")


def test_bounds_k_in_the_config_is_refused_too(tmp_path):
    refused(["bounds", CONFIG, "--derive", "--set", "bounds.k=1000000000000"], tmp_path, "bounds.k 1,000,000,000,000")


def test_config_show_of_dev_zero_ends_in_one_line(tmp_path):
    assert refused(["config", "show", "/dev/zero"], tmp_path) == ["error: /dev/zero: is larger than 4 MiB, not a "
                                                                  "config file"]


def test_a_duplicate_seed_in_a_config_is_refused_by_every_command(tmp_path):
    c = tmp_path / "c.yaml"
    c.write_text(CONFIG.read_text() + "\nseed: 5\n")
    first = next(i for i, ln in enumerate(CONFIG.read_text().splitlines(), 1) if ln.startswith("seed:"))
    line = len(c.read_text().splitlines())
    for cmd in (["config", "show", c], ["simulate", c, "--out", tmp_path / "r"]):
        assert refused(cmd, tmp_path) == [f"error: {c}:{line}: duplicate key seed (first at line {first}); keep one"]

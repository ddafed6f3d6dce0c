"""An output never overlaps an input: refused before anything is removed (issue 33, item 1)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from percopt_cli.cli.main import app
from percopt_cli.core.atomic import atomic_dir, check_output_path, replace_onto
from percopt_cli.core.errors import ArgumentError
from percopt_cli.core.safepaths import SIBLING_EXTRA, check_overlap, noting_inputs

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.yaml"


def tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else b"")
            for p in sorted(root.rglob("*"))}


@pytest.fixture
def inputs(tmp_path, monkeypatch):
    """A fake model and dataset directory and a project folder with its config, in the cwd."""
    monkeypatch.chdir(tmp_path)
    for d, files in {"m": ["model.pt", "model.json"], "d": ["manifest.json", "labels.npz"]}.items():
        (tmp_path / d).mkdir()
        for f in files:
            (tmp_path / d / f).write_bytes(b"user data " + f.encode())
    (tmp_path / "proj").mkdir()
    (tmp_path / "proj" / "cfg.yaml").write_bytes(PAPER.read_bytes())
    return tmp_path


CASES = {  # the examples, and the other shapes of overlap
    "evaluate m --out m": (["evaluate", "m", "--out", "m", "--force"], "is the model directory"),
    "simulate --model m --out m": (["simulate", "proj/cfg.yaml", "--model", "m", "--out", "m", "--force"],
                                   "is the model directory"),
    "train --data d --out d": (["train", "proj/cfg.yaml", "--data", "d", "--out", "d", "--force"], "is the dataset"),
    "simulate proj/cfg --out proj": (["simulate", "proj/cfg.yaml", "--out", "proj", "--force"], "contains the config"),
    "train --out inside --data": (["train", "proj/cfg.yaml", "--data", "d", "--out", "d/x", "--force"],
                                  "lies inside the dataset"),
    "evaluate --out contains --data": (["evaluate", "m", "--data", "d/../d", "--out", ".", "--force"],
                                       "contains the model directory"),
    "gen-data --out the config itself": (["gen-data", "proj/cfg.yaml", "--out", "proj/cfg.yaml", "--force"],
                                         "is the config"),
    "import-data --out the images": (["import-data", "m", "d/manifest.json", "--out", "m", "--force"],
                                     "is the image folder"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_an_out_that_overlaps_an_input_is_refused_and_nothing_is_touched(case, inputs):
    argv, why = CASES[case]
    before = tree(inputs)
    res = CliRunner().invoke(app, argv, catch_exceptions=False)
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --out ") and why in lines[0], res.stderr
    assert tree(inputs) == before  # no file removed, no lock file left


def test_a_symlinked_out_is_resolved_before_the_comparison(inputs):
    os.symlink(inputs / "m", inputs / "alias")
    with noting_inputs([("model directory", Path("m"))]), pytest.raises(ArgumentError, match="is the model"):
        check_output_path(Path("alias"), force=True)


def test_an_out_beside_the_inputs_is_fine(inputs):
    with noting_inputs([("config", Path("proj/cfg.yaml")), ("dataset", Path("d"))]):
        check_overlap(Path("proj/run"))  # inside the config's folder: allowed
        check_overlap(Path("d2"))  # a sibling whose name starts like an input's
        with atomic_dir(Path("out")) as tmp:
            (tmp / "f").write_text("x")
    assert (inputs / "out" / "f").read_text() == "x"


def test_the_rename_itself_never_moves_an_input_aside(inputs):
    (inputs / "new").mkdir()
    with noting_inputs([("dataset", Path("d"))]), pytest.raises(ArgumentError, match="is the dataset"):
        replace_onto(inputs / "new", inputs / "d")
    assert (inputs / "d" / "manifest.json").exists()


@pytest.mark.parametrize("out, why", [(".", "names an existing directory"), ("..", "names an existing directory"),
                                      ("x/..", "names an existing directory")])
def test_out_without_a_name_of_its_own_is_one_line(out, why, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "x").mkdir()
    with pytest.raises(ArgumentError, match=why):
        check_output_path(Path(out), force=True)


def test_cli_out_empty_and_dot_are_one_line(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for out in ("", "."):
        res = CliRunner().invoke(app, ["simulate", str(PAPER), "--out", out, "--force"], catch_exceptions=False)
        assert res.exit_code == 2
        assert res.stderr.strip().splitlines() == [
            "error: --out .: names an existing directory (. or ..), not an output of its own; "
            "give a new name, such as --out run1"], res.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_name_whose_temporary_sibling_is_too_long_is_refused_before_work(tmp_path):
    limit = os.pathconf(tmp_path, "PC_NAME_MAX")
    ok = tmp_path / ("a" * (limit - SIBLING_EXTRA))
    check_output_path(ok, force=False)
    with pytest.raises(ArgumentError, match=f"the name is {limit - SIBLING_EXTRA + 1} bytes"):
        check_output_path(tmp_path / ("a" * (limit - SIBLING_EXTRA + 1)), force=False)
    res = CliRunner().invoke(app, ["simulate", str(PAPER), "--out", str(tmp_path / ("b" * 240))],
                             catch_exceptions=False)
    assert res.exit_code == 2 and "the name is 240 bytes" in res.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_sweep_whose_out_contains_its_sweep_file_is_refused(inputs):
    (inputs / "proj" / "s.yaml").write_text(f"base: {PAPER}\naxes:\n  controller.eta: [0.1, 0.2]\n")
    before = tree(inputs)
    for extra in ([], ["--resume"], ["--force"]):
        res = CliRunner().invoke(app, ["sweep", "proj/s.yaml", "--out", "proj", "--scheduler", "sequential", *extra],
                                 catch_exceptions=False)
        assert res.exit_code == 2, res.output
        assert res.stderr.strip().splitlines() == [
            f"error: --out proj: contains the sweep file {inputs}/proj/s.yaml; choose another --out "
            "(replacing it would delete an input of this command)"], res.stderr
    assert tree(inputs) == before


def test_a_sweep_whose_out_contains_its_base_config_is_refused(inputs):
    (inputs / "sweeps").mkdir()
    (inputs / "sweeps" / "s.yaml").write_text("base: ../proj/cfg.yaml\naxes:\n  controller.eta: [0.1, 0.2]\n")
    before = tree(inputs)
    res = CliRunner().invoke(app, ["sweep", "sweeps/s.yaml", "--out", "proj", "--scheduler", "sequential", "--force"],
                             catch_exceptions=False)
    assert res.exit_code == 2, res.output
    assert res.stderr.strip().splitlines() == [
        f"error: --out proj: contains the base config {inputs}/proj/cfg.yaml; choose another --out "
        "(replacing it would delete an input of this command)"], res.stderr
    assert tree(inputs) == before

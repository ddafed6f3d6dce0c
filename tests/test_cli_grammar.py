"""One CLI grammar (issue 32, item 5): errors under --json, --model alone, --dry-run --json,
"did you mean" (tests/test_config.py) and the completion of enumerated values."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from percopt_cli.cli.common import choices, complete_set
from percopt_cli.cli.main import app

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "roundabout.yaml"


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)


@pytest.mark.parametrize("args", [
    ["simulate", CONFIG, "--out", "{tmp}/run", "--set", "simulation.tau=0", "--json"],
    ["config", "show", CONFIG, "--set", "camera.zoom=2", "--json"],
    ["sweep", "{tmp}/missing.yaml", "--dry-run", "--json"],
])
def test_an_error_under_json_is_a_json_object_on_stdout_and_exit_2(tmp_path, args):
    res = invoke(*[str(a).replace("{tmp}", str(tmp_path)) for a in args])
    assert res.exit_code == 2
    got = json.loads(res.stdout)
    assert got["ok"] is False and got["exit_code"] == 2
    errors = [ln.removeprefix("error: ") for ln in res.stderr.splitlines() if ln.startswith("error: ")]
    assert got["problems"] == errors and len(errors) >= 1  # the same lines as on stderr
    assert list(tmp_path.iterdir()) == []


def test_without_json_an_error_prints_nothing_on_stdout(tmp_path):
    res = invoke("simulate", CONFIG, "--out", tmp_path / "run", "--set", "simulation.tau=0")
    assert res.exit_code == 2 and res.stdout == "" and res.stderr.startswith("error: ")


def test_model_alone_switches_perception_to_the_network_and_says_so(tmp_path):
    res = invoke("simulate", CONFIG, "--out", tmp_path / "run", "--model", tmp_path / "nothing")
    assert res.exit_code == 2
    assert "note: --model: perception.kind is network (the config says exact)" in res.stderr
    assert "--model " + str(tmp_path / "nothing") + ": no such directory" in res.stderr
    said = invoke("simulate", CONFIG, "--out", tmp_path / "run", "--model", tmp_path / "nothing",
                  "--set", "perception.kind=exact")
    assert said.exit_code == 2 and "note:" not in said.stderr  # an explicit kind is kept


def test_sweep_dry_run_json(tmp_path):
    sweep = tmp_path / "s.yaml"
    sweep.write_text(f"base: {CONFIG}\naxes:\n  controller.eta: [0.05, 0.1]\n  cost.safety: [0.01, 0.02]\n")
    res = invoke("sweep", sweep, "--dry-run", "--json")
    assert res.exit_code == 0, res.stderr
    got = json.loads(res.stdout)
    assert got == {"ok": True, "sweep": str(sweep), "points": 4, "axes": ["controller.eta", "cost.safety"],
                   "mode": got["mode"]} and got["mode"] in ("grid", "random")


def test_set_completes_keys_and_enumerated_values():
    assert complete_set("perception.kind=ne") == ["perception.kind=network"]
    assert complete_set("plant.kind=") == ["plant.kind=unicycle", "plant.kind=lti", "plant.kind=python"]
    assert complete_set("simulation.hor") == ["simulation.horizon="]
    assert "simulation." in complete_set("sim")  # a section: the dot, to go on
    assert complete_set("simulation.log_images=") == ["simulation.log_images=true", "simulation.log_images=false"]
    assert complete_set("perception.reject_below=a") == ["perception.reject_below=auto"]
    assert complete_set("nosuch.key=") == []
    assert choices("local", "sequential")("se") == ["sequential"]


def test_backend_completion_is_the_schemas_list():
    import typing

    from percopt_cli.cli.evaluate import _backends
    from percopt_cli.core.config import PerceptionConfig

    assert _backends("") == list(typing.get_args(PerceptionConfig.model_fields["backend"].annotation))
    assert _backends("ch") == ["channels_last"]

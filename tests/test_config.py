"""The experiment file: good files load, every bad input fails with one clear line naming place and fix."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from percopt_cli.cli.main import app
from percopt_cli.core.config import ExperimentConfig, config_to_dict, config_to_yaml, load_config
from percopt_cli.core.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "roundabout.yaml"


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "x.yaml"
    p.write_text(text)
    return p


def _problems(path, overrides=None) -> tuple[str, ...]:
    with pytest.raises(ConfigError) as exc:
        load_config(path, overrides)
    return exc.value.problems


def test_the_paper_config_and_the_defaults_load():
    cfg = load_config(CONFIG)
    assert cfg.camera.size == 64 and cfg.dataset.n == 94_500
    assert cfg.scene.start == (-0.87, -0.14, 0.0) and len(cfg.scene.waypoints) == 5
    assert cfg.scene.roundabout.center == (0.32, -0.11) and cfg.scene.roundabout.island_radius == 0.25
    assert config_to_dict(load_config(None)) == config_to_dict(ExperimentConfig())
    # show -> load round trip
    assert config_to_dict(ExperimentConfig.model_validate(yaml.safe_load(config_to_yaml(cfg)))) == config_to_dict(cfg)


def test_set_overrides_and_seed():
    cfg = load_config(CONFIG, ["camera.size=96", "scene.obstacles[1].radius=0.04", "render.randomize={noise: 0}"], seed=9)
    assert cfg.camera.size == 96 and cfg.scene.obstacles[1].radius == 0.04 and cfg.seed == 9
    assert cfg.render.randomize.noise == 0 and cfg.render.randomize.brightness == 0.08


@pytest.mark.parametrize(
    "text, expected",
    [
        ("camera:\n  size: 64\n  zoom: 2\n", "x.yaml:3: camera.zoom: unknown key"),
        ("camera:\n  size: big\n", "x.yaml:2: camera.size: Input should be a valid integer"),
        ("camera:\n  size: 0\n", "x.yaml:2: camera.size: must be >= 16 (got 0)"),
        ("scene:\n  obstacles:\n  - kind: disc\n    center: [0, 0]\n    radius: -0.1\n",
         "x.yaml:5: scene.obstacles[0].radius: must be > 0"),
        ("scene:\n  start: [2.5, 0.0, 0.0]\n", "scene: start: [2.5, 0.0] is outside the workspace"),
        ("scene:\n  waypoints: [[0.32, -0.11]]\n", "scene: waypoints[0]: [0.32, -0.11] lies inside obstacles[0] (island)"),
        ("camera:\n  center: [5.0, 5.0]\n  extent: 1.0\n", "sees none of the road; move camera.center or enlarge camera.extent"),
        ("dataset:\n  n: 0\n", "x.yaml:2: dataset.n: must be >= 1 (got 0)"),
    ],
)
def test_bad_files_fail_with_one_line_each(tmp_path, text, expected):
    problems = _problems(_write(tmp_path, text))
    assert len(problems) == 1, problems
    assert expected in problems[0], problems[0]
    assert problems[0].startswith(str(tmp_path / "x.yaml"))


def test_yaml_syntax_error_names_line_and_column(tmp_path):
    (p,) = _problems(_write(tmp_path, "camera:\n  size: [64\n  center: 1\n"))
    assert p.startswith(f"{tmp_path / 'x.yaml'}:3:") and "YAML syntax error" in p


def test_missing_and_unreadable_files(tmp_path):
    (p,) = _problems(tmp_path / "none.yaml")
    assert p == f"{tmp_path / 'none.yaml'}: config file not found"
    (p,) = _problems(tmp_path)
    assert "is a directory" in p
    bad = tmp_path / "bin.yaml"
    bad.write_bytes(b"\xff\xfe\x00bad")
    (p,) = _problems(bad)
    assert "cannot read config file" in p


def test_bad_set_is_named_as_such():
    (p,) = _problems(CONFIG, ["camera.size=-3"])
    assert p == "--set: camera.size: must be >= 16 (got -3)"
    (p,) = _problems(CONFIG, ["camera.size"])
    assert p == "--set camera.size: expected section.key=value"
    (p,) = _problems(CONFIG, ["camera.colour=1"])
    assert p == "--set: camera.colour: unknown key"


def test_several_problems_give_several_lines(tmp_path):
    problems = _problems(_write(tmp_path, "camera:\n  size: 0\n  extent: -1\n"))
    assert len(problems) == 2


def test_config_show_and_schema_commands():
    runner = CliRunner()
    res = runner.invoke(app, ["config", "show", str(CONFIG), "--set", "camera.size=32"])
    assert res.exit_code == 0
    assert yaml.safe_load(res.stdout)["camera"]["size"] == 32
    res = runner.invoke(app, ["config", "schema"])
    schema = json.loads(res.stdout)
    assert res.exit_code == 0 and "camera" in schema["properties"]
    res = runner.invoke(app, ["config", "show", "nope.yaml"])
    assert res.exit_code == 2 and res.stderr.strip() == "error: nope.yaml: config file not found"


def test_a_section_check_broken_by_a_set_is_named_as_the_set():
    with pytest.raises(ConfigError) as exc:
        load_config(CONFIG, ["controller.Uc.lower=[1, 0]", "controller.Uc.upper=[0, 1]"])
    assert exc.value.problems == ("--set: controller.Uc: U_c is empty: lower > upper in components [0]",)


def test_every_config_field_is_documented():
    import typing

    from pydantic import BaseModel

    missing = []

    def walk(model: type[BaseModel], prefix: str) -> None:
        for name, field in model.model_fields.items():
            if not field.description:
                missing.append(prefix + name)
            for t in typing.get_args(field.annotation) or (field.annotation,):
                for tt in typing.get_args(t) or (t,):
                    if isinstance(tt, type) and issubclass(tt, BaseModel):
                        walk(tt, f"{prefix}{name}.")

    walk(ExperimentConfig, "")
    assert not missing, f"config fields without a description: {missing}"


def test_shipped_configs_point_at_the_committed_schema_and_it_is_current():
    """configs/*.yaml start with a yaml-language-server line; configs/schema.json is `percopt config schema`."""
    res = CliRunner().invoke(app, ["config", "schema"])
    assert res.exit_code == 0
    committed = (ROOT / "configs" / "schema.json").read_text()
    assert json.loads(committed) == json.loads(res.stdout), "configs/schema.json is stale: run `make schema`"
    for path in sorted((ROOT / "configs").glob("*.yaml")):
        first = path.read_text().splitlines()[0]
        assert first == "# yaml-language-server: $schema=schema.json", f"{path.name}: first line is {first!r}"
        load_config(path)
    from percopt_cli.runs.sweep import load_sweep

    res = CliRunner().invoke(app, ["config", "schema", "--sweep"])
    committed = (ROOT / "configs" / "sweep-schema.json").read_text()
    assert json.loads(committed) == json.loads(res.stdout), "configs/sweep-schema.json is stale: run `make schema`"
    for path in sorted((ROOT / "configs" / "sweeps").glob("*.yaml")):
        first = path.read_text().splitlines()[0]
        assert first == "# yaml-language-server: $schema=../sweep-schema.json", f"{path.name}: first line is {first!r}"
        load_sweep(path)


def test_an_empty_file_is_an_error_not_the_defaults(tmp_path):
    assert _problems(_write(tmp_path, "")) == (f"{tmp_path / 'x.yaml'}: empty file; write `{{}}` for the built-in defaults",)
    assert _problems(_write(tmp_path, "# only a comment\n")) == (
        f"{tmp_path / 'x.yaml'}: empty file; write `{{}}` for the built-in defaults",)
    assert config_to_dict(load_config(_write(tmp_path, "{}\n"))) == config_to_dict(ExperimentConfig())


def test_a_model_preset_fills_its_fields_and_a_conflicting_field_is_an_error(tmp_path):
    from percopt_cli.core.config import MODEL_PRESETS

    cfg = load_config(CONFIG)
    spec = MODEL_PRESETS["default"]
    shown = yaml.safe_load(config_to_yaml(cfg))["model"]
    assert {k: shown[k] for k in spec} == spec  # config show prints what the model uses
    tiny = load_config(CONFIG, ["model.preset=tiny"])
    assert tiny.model.width == MODEL_PRESETS["tiny"]["width"] and tiny.model.depth == MODEL_PRESETS["tiny"]["depth"]
    # a field equal to the preset's is fine; a different one names the conflict and the fix
    assert load_config(CONFIG, ["model.width=32"]).model.width == 32
    problems = _problems(CONFIG, ["model.width=16"])
    assert len(problems) == 1 and "width 16 conflicts with preset default (width 32)" in problems[0]
    assert "set model.preset: custom" in problems[0]
    custom = load_config(_write(tmp_path, "model: {preset: custom, width: 24}\n")).model
    assert (custom.width, custom.head, custom.depth) == (24, "heatmap", [1, 1, 1])
    # the resolved section loads back to itself
    again = load_config(_write(tmp_path, config_to_yaml(cfg)))
    assert config_to_dict(again) == config_to_dict(cfg)
    # --set model.preset on a printed config replaces the architecture it spells out
    printed = _write(tmp_path, config_to_yaml(cfg))
    assert config_to_dict(load_config(printed, ["model.preset=tiny"])) == config_to_dict(tiny)
    assert load_config(printed, ["model.preset=custom", "model.width=24"]).model.width == 24


@pytest.mark.parametrize("override, line", [
    ("simulaton.tau=1", "--set: simulaton: unknown key; did you mean 'simulation'?"),
    ("simulation.horizn=3", "--set: simulation.horizn: unknown key; did you mean 'horizon'?"),
    ("scene.obstacles[0].radiuss=0.1", "--set: scene.obstacles[0].radiuss: unknown key; did you mean 'radius'?"),
    ("scene.obstacles[2].vertice=[]", "--set: scene.obstacles[2].vertice: unknown key; did you mean 'vertices'?"),
    ("camera.zzz=1", "--set: camera.zzz: unknown key"),  # nothing close: no guess
])
def test_an_unknown_key_close_to_a_known_one_says_which(override, line):
    """difflib's closest key of the same section (a disc's keys for a disc, the enclosure's for it)."""
    assert _problems(CONFIG, [override]) == (line,)

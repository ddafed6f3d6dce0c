"""``percopt config show CONFIG`` and ``percopt config schema``."""

from __future__ import annotations

import json

import typer

from percopt_cli.cli import config_init
from percopt_cli.cli.common import ConfigArg, JsonOpt, SeedOpt, SetOpt, console, handle_errors
from percopt_cli.core.config import ExperimentConfig, config_to_dict, config_to_yaml, load_config

app = typer.Typer(help="Inspect experiment files.", no_args_is_help=True)
config_init.register(app)  # percopt config init NAME DIR (cli/config_init.py)


@app.command("show")
@handle_errors
def show(config: ConfigArg, set_: SetOpt = None, seed: SeedOpt = None, as_json: JsonOpt = False) -> None:
    """Print the resolved experiment (defaults and presets filled in, overrides applied) as YAML (or JSON)."""
    cfg = load_config(config, set_, seed)
    if as_json:
        typer.echo(json.dumps(config_to_dict(cfg), indent=2))
        return
    typer.echo(config_to_yaml(cfg), nl=False)


@app.command("schema")
@handle_errors
def schema(sweep: bool = typer.Option(False, "--sweep", help="The sweep file's schema instead.")) -> None:
    """Print the JSON Schema of the experiment file, or of a sweep file (configs/schema.json, configs/sweep-schema.json)."""
    if sweep:
        from percopt_cli.runs.sweep import SweepSpec

        typer.echo(json.dumps(SweepSpec.model_json_schema(), indent=2))
        return
    typer.echo(json.dumps(ExperimentConfig.model_json_schema(), indent=2))


_ = console

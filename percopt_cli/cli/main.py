"""The ``percopt`` command: one module per subcommand, registered here."""

from __future__ import annotations

import typer

from .. import __version__
from . import bounds, config_cmd, evaluate, gen_data, report, simulate, sweep, train

app = typer.Typer(
    name="percopt",
    help="Perception-based sampled-data optimization: datasets, training, closed loop, Theorem 1.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"percopt {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    """percopt: from a scene to a certified closed loop."""


app.command("gen-data")(gen_data.main)
app.command("train")(train.main)
app.command("evaluate")(evaluate.main)
app.command("simulate")(simulate.main)
app.command("report")(report.main)
app.command("bounds")(bounds.main)
app.command("sweep")(sweep.main)
app.add_typer(config_cmd.app, name="config")


def main() -> None:
    app()

"""The ``percopt`` command: one module per subcommand, registered here."""

from __future__ import annotations

import typer

from percopt_cli import __version__
from percopt_cli.cli import (
    bounds,
    config_cmd,
    evaluate,
    foxglove_layout,
    gen_data,
    import_data,
    report,
    simulate,
    sweep,
    train,
)

app = typer.Typer(
    name="percopt",
    help="Perception-based sampled-data optimization: datasets, training, closed loop, Theorem 1.",
    no_args_is_help=True,
    add_completion=True,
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
app.command("import-data")(import_data.main)
app.command("train")(train.main)
app.command("evaluate")(evaluate.main)
app.command("simulate")(simulate.main)
app.command("report")(report.main)
app.command("bounds")(bounds.main)
app.command("sweep")(sweep.main)
app.add_typer(config_cmd.app, name="config")
app.command("foxglove-layout")(foxglove_layout.main)


_COMMAND: list = []


def command():
    """The click command of :data:`app`, built once per process (building it takes ~0.05 s
    of a command's start, and repeated in-process calls, such as the config fuzzer's, add up)."""
    if not _COMMAND:
        _COMMAND.append(typer.main.get_command(app))
    return _COMMAND[0]


def main() -> None:
    """Entry point: usage errors become one ``error:`` line and exit code 2."""
    import sys

    try:  # typer >= 0.20 vendors click
        from typer import _click as click
    except ImportError:  # pragma: no cover
        import click

    from percopt_cli.cli.exits import PROCESS_EXITS

    # The process ends with the command (not a caller's in-process run, whose streams are
    # redirected): a signal after an output is complete stays deferred through the exit.
    PROCESS_EXITS[0] = sys.stdout is sys.__stdout__ and sys.stderr is sys.__stderr__
    try:
        rv = command()(standalone_mode=False, prog_name="percopt")  # also under python -m percopt_cli
    except click.exceptions.UsageError as exc:
        if type(exc).__name__ == "NoArgsIsHelpError":
            click.echo(exc.format_message())
            sys.exit(0)
        hint = f" (see: percopt {exc.ctx.command_path.split(' ', 1)[1]} --help)" if exc.ctx and " " in exc.ctx.command_path else ""
        click.echo(f"error: {exc.format_message()}{hint}", err=True)
        sys.exit(2)
    except typer.Abort:
        click.echo("interrupted", err=True)
        sys.exit(130)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    sys.exit(rv if isinstance(rv, int) else 0)

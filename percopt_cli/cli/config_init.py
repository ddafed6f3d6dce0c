"""``percopt config init NAME DIR [--force]``: a shipped config copied out, with its schema (core/init_config.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from percopt_cli.cli.common import ForceOpt, handle_errors

NameArg = Annotated[str, typer.Argument(metavar="NAME", help="A shipped config: roundabout, paper, certified, "
                                        "sweeps/noise, sweeps/tau_eta (percopt config init --list).")]
DirArg = Annotated[Path, typer.Argument(metavar="DIR", help="The folder to write into (created if its parent exists).")]


@handle_errors
def init(name: NameArg = "", out_dir: Annotated[Path | None, typer.Argument(metavar="DIR", show_default=False,
         help="The folder to write into (created if its parent exists).")] = None, force: ForceOpt = False,
         list_: Annotated[bool, typer.Option("--list", help="Print the shipped configs' names.")] = False) -> None:
    """Write a shipped config (with the JSON Schema its first line names; a sweep with its base) into DIR."""
    from percopt_cli.core.errors import ArgumentError
    from percopt_cli.core.init_config import write_init
    from percopt_cli.core.shipped import shipped_names

    if list_:
        typer.echo("\n".join(shipped_names()))
        return
    if not name or out_dir is None:
        raise ArgumentError("config init needs NAME and DIR (names: " + ", ".join(shipped_names()) + ")")
    written = write_init(name, out_dir, force=force)
    typer.echo(f"wrote {', '.join(str(p) for p in written)}" if written else f"{out_dir}: already up to date")


def register(app: typer.Typer) -> None:
    app.command("init")(init)

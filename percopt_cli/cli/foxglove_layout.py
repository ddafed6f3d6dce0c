"""``percopt foxglove-layout [RUN.mcap] [--episodes N] [--train] > layout.json``: a Foxglove layout (io/layouts.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from percopt_cli.cli.common import handle_errors


@handle_errors
def main(
    run: Annotated[Optional[Path], typer.Argument(metavar="[RUN.mcap]", help="Fit the layout to this run's episodes.")] = None,
    episodes: Annotated[Optional[int], typer.Option("--episodes", metavar="N",
                                                    help="Episodes the run logged (default 4, or RUN.mcap's).")] = None,
    train: Annotated[bool, typer.Option("--train", help="The layout of a train.mcap instead.")] = False,
) -> None:
    """Print a Foxglove layout (Layout -> Import from file): a run.mcap's, fitted to its episodes, or a train.mcap's."""
    from percopt_cli.core.errors import ArgumentError, DataError
    from percopt_cli.io.layouts import episodes_of, layout_json, run_layout, train_layout

    if train:
        if run is not None or episodes is not None:
            raise ArgumentError("--train takes neither RUN.mcap nor --episodes")
        typer.echo(layout_json(train_layout()), nl=False)
        return
    if run is not None and episodes is not None:
        raise ArgumentError("give RUN.mcap or --episodes, not both")
    if episodes is not None and episodes < 1:
        raise ArgumentError(f"--episodes {episodes}: must be at least 1")
    if run is not None:
        if not run.is_file():
            raise ArgumentError(f"{run}: no such file")
        try:
            episodes = episodes_of(run)
        except DataError:
            raise
        except Exception as exc:  # noqa: BLE001 - not an MCAP file: one line
            raise DataError(f"{run}: not a readable run.mcap ({type(exc).__name__}: {exc})") from None
    typer.echo(layout_json(run_layout(episodes if episodes is not None else 4)), nl=False)

"""What every subcommand shares: options, error handling, progress bars, threads."""

from __future__ import annotations

import contextlib
import functools
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from percopt_cli.core.errors import PercoptError

console = Console()
err_console = Console(stderr=True, highlight=False, soft_wrap=True)

ConfigArg = Annotated[Path, typer.Argument(help="Experiment YAML file.", show_default=False)]
SetOpt = Annotated[
    Optional[list[str]],
    typer.Option("--set", help="Override a config value: section.key=value (value parsed as YAML). Repeatable."),
]
SeedOpt = Annotated[Optional[int], typer.Option("--seed", help="Root seed (replaces the config's seed).")]
ForceOpt = Annotated[bool, typer.Option("--force", help="Replace an existing output.")]
ThreadsOpt = Annotated[
    Optional[int],
    typer.Option("--threads", min=1, help="Threads for numpy/torch/OpenCV (default: the number of cores)."),
]


def fail(*problems: str, code: int = 2) -> None:
    """Print one line per problem to stderr and exit with ``code``.

    Code 2 (bad input) lines start with ``error:``; code 1 is a verdict, not an error,
    and its lines start with ``verdict:``.
    """
    prefix = "verdict" if code == 1 else "error"
    for p in problems:
        err_console.print(f"{prefix}: {p}", markup=False, highlight=False)
    raise typer.Exit(code)


def handle_errors(fn: Callable) -> Callable:
    """Turn PercoptError into one line per problem + its exit code, Ctrl-C into 130."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except PercoptError as exc:
            fail(*exc.problems, code=exc.exit_code)
        except KeyboardInterrupt:
            err_console.print("interrupted: no complete output was written", markup=False)
            raise typer.Exit(130) from None

    return wrapper


def set_threads(threads: int | None) -> int:
    """Set the thread count of OpenCV (and torch when loaded later); returns it."""
    n = threads or os.cpu_count() or 1
    os.environ["PERCOPT_THREADS"] = str(n)
    try:
        import cv2

        cv2.setNumThreads(n)
    except Exception:  # noqa: BLE001 - OpenCV is optional for some commands
        pass
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(n)
    return n


@contextlib.contextmanager
def progress_bar(description: str, total: int | None, unit: str = "it", enabled: bool = True) -> Iterator[Callable]:
    """A rich progress bar with rate and ETA; yields ``advance(n=1, **fields)``.

    Extra fields (loss, error) are shown after the bar.
    """
    fields: dict[str, str] = {"info": ""}
    columns = [
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]}"),
        TimeElapsedColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"),
    ]
    with Progress(*columns, console=err_console, disable=not enabled, transient=False) as prog:
        task = prog.add_task(description, total=total, rate="", info="")

        def advance(n: int = 1, **info: Any) -> None:
            prog.advance(task, n)
            t = prog.tasks[0]
            speed = t.finished_speed or t.speed
            rate = f"{speed:,.0f} {unit}/s" if speed else ""
            if info:
                fields["info"] = "  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in info.items())
            prog.update(task, rate=rate, info=fields["info"])

        yield advance


def prepare_kernels(renderer: Any) -> None:
    """Compile (first use on this machine) or load the renderer's numba kernels, before any clock starts.

    While numba compiles, a spinner says "compiling kernels (first use on this machine)";
    afterwards one line gives the time. When every kernel comes from numba's cache (a
    second or so), nothing is shown. Rates printed after this never include compile time.
    """
    from percopt_cli.imaging.warm import prepare

    status = err_console.status("compiling kernels (first use on this machine) ...")
    shown: list[bool] = []

    def started() -> None:
        shown.append(True)
        status.start()

    try:
        done = prepare(renderer, on_compile=started)
    finally:
        if shown:
            status.stop()
    if done.compiled:
        err_console.print(f"compiled kernels in {done.seconds:.1f} s (first use on this machine; "
                          "later runs load them from numba's cache)", markup=False)

"""What every subcommand shares: options, error handling, progress bars, threads."""

from __future__ import annotations

import contextlib
import functools
import json
import os
import re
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

def complete_set(incomplete: str) -> list[str]:
    """Shell completion of ``--set``: dotted keys of the experiment file, and after ``=`` the
    values of an enumerated field (``perception.kind=`` -> exact, noisy, network, ...)."""
    import typing

    from pydantic import BaseModel

    from percopt_cli.core.config import ExperimentConfig
    from percopt_cli.core.overrides import _model_at

    def literals(tp: Any) -> list[str]:
        if tp is bool:
            return ["true", "false"]
        if typing.get_origin(tp) is typing.Literal:
            return [str(a) for a in typing.get_args(tp)]
        return [v for a in typing.get_args(tp) for v in literals(a)]

    key, eq, value = incomplete.partition("=")
    parts = tuple(key.split("."))
    holder = _model_at(ExperimentConfig, parts)
    if holder is None:
        return []
    if eq:
        field = holder.model_fields.get(parts[-1])
        values = literals(field.annotation) if field is not None else []
        return [f"{key}={v}" for v in values if v.startswith(value)]
    head = ".".join(parts[:-1])
    out = []
    for name, field in holder.model_fields.items():
        if name.startswith(parts[-1]):
            nested = isinstance(field.annotation, type) and issubclass(field.annotation, BaseModel)
            out.append(f"{head + '.' if head else ''}{name}{'.' if nested else '='}")
    return out


def choices(*values: str) -> Callable[[str], list[str]]:
    """Shell completion of an option with enumerated values."""
    return lambda incomplete: [v for v in values if v.startswith(incomplete)]


ConfigArg = Annotated[Path, typer.Argument(help="Experiment YAML file.", show_default=False, metavar="CONFIG")]
SetOpt = Annotated[
    Optional[list[str]],
    typer.Option("--set", metavar="KEY=VALUE", autocompletion=complete_set,
                 help="Override a config value: section.key=value (value parsed as YAML). Repeatable."),
]
SeedOpt = Annotated[Optional[int], typer.Option("--seed", metavar="N", help="Root seed (replaces the config's seed).")]
ForceOpt = Annotated[bool, typer.Option("--force", help="Replace an existing output.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print a machine-readable JSON summary on stdout (instead of tables).")]
NoSpaceCheckOpt = Annotated[
    bool,
    typer.Option("--no-space-check", help="Start even if the output's volume has less free space than the job "
                 "needs (a shared volume's free space is a soft limit)."),
]
ThreadsOpt = Annotated[
    Optional[int],
    typer.Option("--threads", metavar="N", min=1, help="Threads for numpy/torch/OpenCV, and processes for compiling the kernels on first use (default: the number of cores)."),
]


_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f\u2028\u2029]")


def one_line(text: str) -> str:
    """``text`` with control characters (newlines, escape sequences) written as escapes:
    a problem quoted from a user's file stays one line and cannot drive the terminal."""
    return _CONTROL.sub(lambda m: m.group().encode("unicode_escape").decode("ascii"), str(text))


MAX_PROBLEMS = 20
"""At most this many problem lines; the rest are counted on one more ("and 999,990 more")."""


def fail(*problems: str, code: int = 2) -> None:
    """Print one line per problem to stderr (at most :data:`MAX_PROBLEMS`) and exit with ``code``.

    Code 2 (bad input) lines start with ``error:``; code 1 is a verdict, not an error,
    and its lines start with ``verdict:``.
    """
    prefix = "verdict" if code == 1 else "error"
    shown = problems[:MAX_PROBLEMS] if len(problems) > MAX_PROBLEMS + 1 else problems
    for p in shown:
        err_console.print(f"{prefix}: {one_line(p)[:2000]}", markup=False, highlight=False)
    if len(shown) < len(problems):
        err_console.print(f"{prefix}: and {len(problems) - len(shown):,} more", markup=False, highlight=False)
    raise typer.Exit(code)


_CLAIMS: list[contextlib.ExitStack] = []  # the running command's held output locks


def claim(target: Path, force: bool, what: str = "output directory", check: bool = True) -> None:
    """Lock ``target`` and check it, for the rest of the command (:func:`~percopt_cli.core.atomic.claim_output`):
    a second writer of the same --out is refused, and the check cannot race another writer.
    ``check=False``: only the lock (a command with its own rules for an existing target)."""
    from percopt_cli.core.atomic import claim_output, output_lock
    from percopt_cli.core.safepaths import check_overlap

    if not _CLAIMS:
        raise RuntimeError("claim() holds a lock for a command: call it inside one wrapped by handle_errors")
    check_overlap(target, inside=check)  # before the lock file is made beside it
    _CLAIMS[-1].enter_context(claim_output(target, force, what) if check else output_lock(target))


def check_resources(footprint: Any, no_space_check: bool = False) -> None:
    """Refuse a job whose memory or disk (unless ``no_space_check``) does not fit; before any progress bar."""
    from percopt_cli.core.resources import check

    check(footprint, space_check=not no_space_check)


_INPUT_NAMES = {"config": "config", "model_dir": "model directory", "model": "model directory",
                "data": "dataset", "log": "log", "images": "image folder", "labels": "labels file",
                "sweep_file": "sweep file", "run_dir": "run directory", "verify": "dataset"}
OUTPUT_ARGS = ("out",)


def fail_json(*problems: str, code: int = 2) -> None:
    """Under ``--json``: bad input (code 2) as one JSON object on stdout, ``{"ok": false,
    "exit_code": 2, "problems": [...]}``, beside the same lines on stderr. A verdict (code 1)
    comes after the command's own JSON report, so it stays on stderr alone."""
    if code == 2:
        typer.echo(json.dumps({"ok": False, "exit_code": code, "problems": [one_line(p) for p in problems]},
                              indent=2))
    fail(*problems, code=code)


def command_inputs(kwargs: dict[str, Any]) -> list[tuple[str, Path]]:
    """The path arguments of a command but its output: what ``--out`` must never overlap."""
    return [(_INPUT_NAMES.get(k, k.replace("_", " ")), v) for k, v in kwargs.items()
            if isinstance(v, Path) and k not in OUTPUT_ARGS]


def handle_errors(fn: Callable) -> Callable:
    """Turn PercoptError into one line per problem + its exit code, an OS error of the machine
    (a full disk, :mod:`~percopt_cli.cli.exits`) into one line + exit 2, Ctrl-C into 130;
    a signal after an output was renamed into place waits for the end of the command (exit 0).
    Bad input to a command called with ``--json`` (``as_json``) is also a JSON object on stdout.

    The command's path arguments but ``--out`` are noted as its inputs, which no output
    may overlap (:mod:`~percopt_cli.core.safepaths`). Output locks taken with
    :func:`claim` are released when the command ends, however it ends.
    """
    from percopt_cli.cli.exits import deferring_after_commit, os_error_line
    from percopt_cli.core.safepaths import noting_inputs

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            with contextlib.ExitStack() as stack:
                stack.enter_context(deferring_after_commit())
                stack.enter_context(noting_inputs(command_inputs(kwargs)))
                _CLAIMS.append(stack)
                try:
                    return fn(*args, **kwargs)
                finally:
                    _CLAIMS.remove(stack)
        except PercoptError as exc:
            (fail_json if kwargs.get("as_json") else fail)(*exc.problems, code=exc.exit_code)
        except (OSError, RuntimeError) as exc:
            line = os_error_line(exc)
            if line is None:
                raise
            (fail_json if kwargs.get("as_json") else fail)(line)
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


@contextlib.contextmanager
def lazy_progress(description: str, total: int, unit: str) -> Iterator[Callable[[int], None]]:
    """:func:`progress_bar` opened by the first ``advance(k)``: input errors raised before any
    work is done print alone, without an empty bar above them."""
    with contextlib.ExitStack() as stack:
        bar: list[Callable] = []

        def advance(k: int) -> None:
            if not bar:
                bar.append(stack.enter_context(progress_bar(description, total=total, unit=unit)))
            bar[0](k)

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


def json_text(data: Any) -> str:
    """``data`` as indented JSON; numpy scalars and arrays become numbers and lists, and a
    non-finite float (an infinite constant where an assumption fails) becomes ``null``:
    JSON has no infinity, and ``--json`` output must parse everywhere."""
    import math

    import numpy as np

    def clean(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, np.ndarray):
            return clean(v.tolist())
        if isinstance(v, (np.floating, np.integer, np.bool_)):
            v = v.item()
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    return json.dumps(clean(data), indent=2, allow_nan=False)

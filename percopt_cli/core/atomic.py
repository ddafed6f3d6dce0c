"""Atomic output directories and files.

Every output is built under a temporary sibling (``.NAME.partial-<pid>-<rand>``) and
renamed onto its target only when complete, so an interrupted job (Ctrl-C, SIGTERM, a
kill) never leaves a directory or file that looks complete.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
from collections.abc import Iterator
from pathlib import Path

from percopt_cli.core.errors import ArgumentError

PARTIAL_TAG = ".partial-"


def check_output_path(target: Path, force: bool, what: str = "output") -> None:
    """Refuse an unusable output path before any work starts.

    Raises :class:`ArgumentError` when the target exists (without ``force``), is a file
    where a directory is expected, or its parent is missing or not writable.
    """
    target = Path(target)
    parent = target.parent if str(target.parent) else Path(".")
    if target.exists() or target.is_symlink():
        if not force:
            raise ArgumentError(f"{target}: {what} already exists; pass --force to replace it")
        if target.is_file() and what.endswith("directory"):
            raise ArgumentError(f"{target}: is a file, not a directory; remove it or choose another --out")
    if not parent.exists():
        raise ArgumentError(f"{target}: parent directory {parent} does not exist")
    if not parent.is_dir():
        raise ArgumentError(f"{target}: parent {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ArgumentError(f"{target}: parent directory {parent} is not writable")


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM into KeyboardInterrupt while the block runs, so cleanup code runs."""

    def handler(signum, frame):  # noqa: ARG001
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def partial_name(target: Path) -> Path:
    """A unique temporary sibling of ``target`` whose name marks it as incomplete."""
    target = Path(target)
    return target.with_name(f".{target.name}{PARTIAL_TAG}{os.getpid()}-{secrets.token_hex(4)}")


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        path.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_dir(target: Path, force: bool = False, keep_partial: bool = False) -> Iterator[Path]:
    """Yield a temporary directory that becomes ``target`` when the block succeeds.

    On any exception (KeyboardInterrupt and SIGTERM included) the temporary directory
    is removed, unless ``keep_partial`` (used by resumable jobs, whose partial
    directory keeps its ``.partial-`` name and so never looks complete).
    """
    target = Path(target)
    check_output_path(target, force, "output directory")
    tmp = partial_name(target)
    tmp.mkdir()
    try:
        with sigterm_as_interrupt():
            yield tmp
            if target.exists() or target.is_symlink():
                old = partial_name(target)
                os.replace(target, old)
                os.replace(tmp, target)
                _remove(old)
            else:
                os.replace(tmp, target)
    except BaseException:
        if not keep_partial:
            _remove(tmp)
        raise


@contextlib.contextmanager
def atomic_file(target: Path) -> Iterator[Path]:
    """Yield a temporary path that is renamed onto ``target`` when the block succeeds."""
    target = Path(target)
    tmp = partial_name(target)
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        _remove(tmp)
        raise

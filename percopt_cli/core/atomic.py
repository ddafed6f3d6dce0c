"""Atomic output directories and files, one writer per output.

Every output is built under a temporary sibling (``.NAME.partial-<pid>-<rand>``) and
renamed onto its target only when complete, so an interrupted job (Ctrl-C, SIGTERM, a
kill) never leaves a directory or file that looks complete.

One process writes an output at a time: :func:`output_lock` holds an exclusive
``fcntl.flock`` on ``.NAME.lock`` beside the target, taken *before* the target is checked
(:func:`claim_output`), so two writers cannot both find the target missing. The lock dies
with its process (a ``kill -9`` included), so a lock file left by a killed writer is not
locked and the next writer simply takes it; the file records the holder's pid for the
message a second writer gets. Partial siblings of a killed writer are removed by the
next writer of the same target (:func:`remove_stale_partials`).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import re
import secrets
import shutil
import signal
import stat
from collections.abc import Callable, Iterator
from pathlib import Path

from percopt_cli.core.errors import ArgumentError, BusyError
from percopt_cli.core.safepaths import check_name, check_overlap

PARTIAL_TAG = ".partial-"
LOCK_SUFFIX = ".lock"


def check_output_path(target: Path, force: bool, what: str = "output") -> None:
    """Refuse an unusable output path before any work starts.

    Raises :class:`ArgumentError` when the target has no name of its own (``.``, ``''``) or
    one too long for its temporary sibling, equals, contains or lies inside an input of the
    command (:func:`~percopt_cli.core.safepaths.check_overlap`), exists (without
    ``force``), is a file where a directory is expected, or its parent is missing or not
    writable.
    """
    check_name(target)
    target = Path(target)
    check_overlap(target)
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


def lock_path(target: Path) -> Path:
    """The lock file of ``target``: ``.NAME.lock`` beside it (``.`` and ``..`` by their real name)."""
    target = Path(target)
    if target.name in ("", ".", ".."):
        target = Path(os.path.abspath(target))
    return target.with_name(f".{target.name}{LOCK_SUFFIX}")


_HELD: dict[str, list[int]] = {}  # absolute lock path -> [fd, depth]: this process's locks


def _drop_inherited() -> None:
    """In a forked child: forget the parent's locks without unlocking them (closing the
    child's copies leaves the parent's lock in place, and the lock then dies with the parent)."""
    for fd, _ in _HELD.values():
        with contextlib.suppress(OSError):
            os.close(fd)
    _HELD.clear()


os.register_at_fork(after_in_child=_drop_inherited)


def _holder(fd: int) -> str:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
    except OSError:
        text = ""
    return f"pid {text}" if text.isdigit() else "pid unknown"


BUSY_HINT = "wait for it or choose another --out"


def _acquire(target: Path, path: Path, hint: str) -> int:
    parent = path.parent
    if not parent.is_dir():
        raise ArgumentError(f"{target}: parent directory {parent} does not exist")
    while True:
        fd = _open_lock(target, path)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            who = _holder(fd)
            os.close(fd)
            raise BusyError(f"{target} is being written by another percopt process ({who}); {hint}") from None
        # A finishing writer unlinks the file it held: lock the file that is at the path now.
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            return fd
        os.close(fd)


def _open_lock(target: Path, path: Path) -> int:
    """Open (or create) the lock file without following a symlink, and refuse anything but
    a plain file of its own (a hard link to a user's file would be truncated through it)."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW | os.O_NONBLOCK, 0o644)
    except OSError as exc:
        if exc.errno == errno.ELOOP or path.is_symlink():
            raise ArgumentError(f"{target}: the lock file {path} is a symbolic link; percopt never writes "
                                "through one (remove it if it is not yours)") from None
        raise ArgumentError(f"{target}: cannot create the lock file {path} ({exc.strerror}); "
                            f"is {path.parent} writable?") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_nlink > 1:
        os.close(fd)
        kind = "a hard link to another file" if stat.S_ISREG(st.st_mode) else "not a plain file"
        raise ArgumentError(f"{target}: the lock file {path} is {kind}; percopt never writes through one "
                            "(remove it if it is not yours)")
    return fd


@contextlib.contextmanager
def output_lock(target: Path, hint: str = BUSY_HINT) -> Iterator[Path]:
    """Hold the exclusive lock of ``target`` while the block runs (re-entrant in one process).

    Raises
    ------
    BusyError
        Another process holds it: ``D is being written by another percopt process (pid N)``.
    ArgumentError
        The parent directory is missing or the lock file cannot be created.
    """
    target = Path(target)
    path = lock_path(target)
    key = os.path.abspath(path)
    if key in _HELD:
        _HELD[key][1] += 1
    else:
        _HELD[key] = [_acquire(target, path, hint), 1]
    try:
        yield path
    finally:
        entry = _HELD[key]
        entry[1] -= 1
        if entry[1] == 0:
            del _HELD[key]
            with contextlib.suppress(OSError):
                os.unlink(path)  # still locked: a writer that opened it retries on the new file
            os.close(entry[0])


@contextlib.contextmanager
def claim_output(target: Path, force: bool, what: str = "output directory") -> Iterator[None]:
    """Lock ``target``, then check it (:func:`check_output_path`): the one writer that may create it."""
    with output_lock(target):
        check_output_path(target, force, what)
        yield


_PARTIAL = re.compile(r"^\.(?P<name>.+)\.partial-(?:old-)?(?P<pid>\d+)(?:-[0-9a-f]{8})?$")


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_partials(target: Path, keep: Callable[[Path], bool] | None = None) -> list[Path]:
    """Remove the partial siblings of ``target`` that killed writers left (their pid is gone).

    Call it holding the target's lock. ``keep(path)`` spares resumable ones (a training
    checkpoint); a fixed-name partial (a sweep's ``.NAME.partial-sweep``) never matches.
    Returns what was removed.
    """
    target = Path(target)
    parent = target.parent if str(target.parent) else Path(".")
    removed = []
    try:
        entries = list(parent.iterdir())
    except OSError:
        return removed
    for p in entries:
        m = _PARTIAL.match(p.name)
        if not m or m.group("name") != target.name or _alive(int(m.group("pid"))):
            continue
        if keep is not None and keep(p):
            continue
        _remove(p)
        removed.append(p)
    return removed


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
        if signal.getsignal(signal.SIGTERM) is handler:  # not replaced by an on-commit deferral
            signal.signal(signal.SIGTERM, previous)


ON_COMMIT: list[Callable[[], None]] = []
"""Called just before an output is renamed into place (the CLI defers SIGINT and SIGTERM
from there: once the output is complete, the command has succeeded)."""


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

    The target's lock is held for the whole block (:func:`claim_output`). On any exception (KeyboardInterrupt and SIGTERM included) the temporary directory
    is removed, unless ``keep_partial`` (used by resumable jobs, whose partial
    directory keeps its ``.partial-`` name and so never looks complete).
    """
    target = Path(target)
    with claim_output(target, force, "output directory"):
        remove_stale_partials(target)
        tmp = partial_name(target)
        tmp.mkdir()
        try:
            with sigterm_as_interrupt():
                yield tmp
                replace_onto(tmp, target)
        except BaseException:
            if not keep_partial:
                _remove(tmp)
            raise


def replace_onto(tmp: Path, target: Path) -> None:
    """Rename the finished ``tmp`` onto ``target``, moving an existing target aside first
    (a kill in between leaves no target, and a partial that the next writer removes).
    An input of the command is never moved aside (:func:`~percopt_cli.core.safepaths.check_overlap`).
    The :data:`ON_COMMIT` hooks run first."""
    for hook in ON_COMMIT:
        hook()
    if target.exists() or target.is_symlink():
        check_overlap(target)
        old = partial_name(target)
        os.replace(target, old)
        os.replace(tmp, target)
        _remove(old)
    else:
        os.replace(tmp, target)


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

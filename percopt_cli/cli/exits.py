"""Exit codes that tell the truth: OS errors as one line, signals after the output is complete.

A write that fails for the machine's reasons (a full disk or quota, a read-only volume,
too many open files, a name too long) is one ``error:`` line and exit 2; the partial
output was already removed by the atomic writer it escaped from. Once an output has been
renamed into place the command has succeeded: SIGINT and SIGTERM are deferred from that
moment (:data:`~percopt_cli.core.atomic.ON_COMMIT`) to the end of the command, so a late
Ctrl-C neither prints "interrupted" nor turns a complete output into exit 130 or 143.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import signal
import threading
from collections.abc import Iterator

OS_ERRORS = {
    errno.ENOSPC: "no space left on the device",
    errno.EDQUOT: "the disk quota is exhausted",
    errno.EROFS: "the file system is read-only",
    errno.EMFILE: "too many open files (raise `ulimit -n`)",
    errno.ENFILE: "too many open files on the system",
    errno.ENAMETOOLONG: "a file name is too long for the file system",
    errno.EFBIG: "a file is larger than the file system or `ulimit -f` allows",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.EIO: "an input/output error on the device",
}

_PARTIAL = re.compile(r"(?<![^/])\.([^/]+?)\.partial-[^/]*")
_TORCH_WRITE = ("PytorchStreamWriter failed writing", "file write failed")


def os_error_line(exc: BaseException) -> str | None:
    """One line for an OS error of the machine (None: a bug, left to surface as one)."""
    if isinstance(exc, OSError) and exc.errno in OS_ERRORS:
        where = _PARTIAL.sub(r"\1", os.fsdecode(exc.filename)) if exc.filename else ""  # the output's own name
        name = errno.errorcode.get(exc.errno, str(exc.errno))
        return (f"{where + ': ' if where else ''}{OS_ERRORS[exc.errno]} ({name}); "
                "nothing was written (the partial output was removed)")
    if isinstance(exc, RuntimeError) and any(t in str(exc) for t in _TORCH_WRITE):
        return ("writing the model failed (no space left on the device, or the volume refused the write); "
                "nothing was written (the partial output was removed)")
    return None


class SignalDeferral:
    """SIGINT and SIGTERM recorded instead of acted on, from the commit of an output on."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.saved: dict[int, object] = {}
        self.active = False
        self.pending: list[int] = []

    def save(self) -> None:
        if threading.current_thread() is threading.main_thread():
            self.saved = {s: signal.getsignal(s) for s in self.SIGNALS}

    def start(self) -> None:
        """Called just before the final rename (main thread only; elsewhere signals stay as they are)."""
        if self.active or not self.saved or threading.current_thread() is not threading.main_thread():
            return
        for s in self.SIGNALS:
            signal.signal(s, self._record)
        self.active = True

    def _record(self, signum, frame) -> None:  # noqa: ARG002
        self.pending.append(signum)

    def restore(self) -> None:
        if self.active:
            for s, h in self.saved.items():
                signal.signal(s, h)
            self.active = False


PROCESS_EXITS = [False]
"""Set by ``percopt``'s entry point: the process ends after the command, so a deferral is
kept to the exit (a signal during the interpreter's shutdown is recorded, not a traceback)."""


@contextlib.contextmanager
def deferring_after_commit() -> Iterator[SignalDeferral]:
    """Run a command with :class:`SignalDeferral` hooked to every output commit."""
    from percopt_cli.core.atomic import ON_COMMIT

    d = SignalDeferral()
    d.save()
    ON_COMMIT.append(d.start)
    try:
        yield d
    finally:
        ON_COMMIT.remove(d.start)
        if not PROCESS_EXITS[0]:
            d.restore()

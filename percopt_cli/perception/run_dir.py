"""The partial model directory a training writes into, its checkpoint, and Ctrl-C between steps.

The directory is renamed onto the target only when the model is complete; an interrupted
run leaves its partial directory (with ``checkpoint.pt``) for ``--resume``.
"""

from __future__ import annotations

import contextlib
import shutil
import signal
import threading
from collections.abc import Iterator
from pathlib import Path

from percopt_cli.core.atomic import PARTIAL_TAG, claim_output, partial_name, remove_stale_partials, replace_onto

__all__ = ["CHECKPOINT_FILE", "find_partial", "resumable_dir", "deferred_interrupts"]

CHECKPOINT_FILE = "checkpoint.pt"


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[threading.Event]:
    """SIGINT/SIGTERM set a flag instead of raising, so a step is never cut in half."""
    flag = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum, frame):  # noqa: ARG001
        flag.set()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield flag
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def find_partial(target: Path) -> Path | None:
    """The newest partial output of ``target`` holding a checkpoint, or None."""
    target = Path(target)
    parent = target.parent if str(target.parent) else Path(".")
    prefix = f".{target.name}{PARTIAL_TAG}"
    found = [p for p in parent.glob(f"{prefix}*") if p.is_dir() and (p / CHECKPOINT_FILE).is_file()]
    return max(found, key=lambda p: (p.stat().st_mtime, p.name)) if found else None


@contextlib.contextmanager
def resumable_dir(target: Path, force: bool = False, resume: bool = False) -> Iterator[Path]:
    """Yield the partial directory a training run writes into; rename it onto ``target`` at the end.

    With ``resume`` the newest partial directory of ``target`` that holds a checkpoint is
    reused (a fresh one when none exists). On an error or interruption a partial
    directory that holds a checkpoint stays, under its ``.partial-`` name, so it never
    looks complete and ``--resume`` can continue from it; one without is removed.
    """
    target = Path(target)
    with claim_output(target, force):
        remove_stale_partials(target, keep=lambda p: (p / CHECKPOINT_FILE).is_file())
        tmp = find_partial(target) if resume else None
        if tmp is None:
            tmp = partial_name(target)
            tmp.mkdir()
        try:
            yield tmp
        except BaseException:
            if not (tmp / CHECKPOINT_FILE).is_file():  # nothing to resume: leave nothing behind
                shutil.rmtree(tmp, ignore_errors=True)
            raise
        (tmp / CHECKPOINT_FILE).unlink(missing_ok=True)
        replace_onto(tmp, target)
        remove_stale_partials(target)  # killed runs' checkpoints: the finished model supersedes them

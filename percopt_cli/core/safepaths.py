"""Output paths that cannot hurt a user's files: checked before anything is removed.

A command's inputs (its config, ``--model``, ``--data``, ``--log``, ...) are noted for the
run of the command (:func:`noting_inputs`; the CLI notes every path argument but
``--out``). :func:`check_overlap` then refuses an output that equals an input, contains
one (the config's own folder, say) or lies inside an input directory, since ``--force``
would replace it. :func:`check_name` refuses ``--out .``, ``--out ''`` and names whose
temporary sibling (``.NAME.partial-PID-HEX``) or lock (``.NAME.lock``) would pass the
file system's name limit, so a long name fails before the work, not at the rename.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable, Iterator
from pathlib import Path

from percopt_cli.core.errors import ArgumentError

_INPUTS: list[tuple[str, str]] = []  # (what, resolved path): the running command's inputs

# ".NAME.partial-old-" + the largest Linux pid (7 digits, pid_max 4194304) + "-" + 8 hex digits
SIBLING_EXTRA = len("..partial-old-") + 7 + 1 + 8


def resolved(path: Path | str) -> str:
    """``path`` made absolute with every symlink resolved (the parts that exist)."""
    return os.path.realpath(os.path.abspath(os.fspath(path)))


@contextlib.contextmanager
def noting_inputs(inputs: Iterable[tuple[str, Path | str]]) -> Iterator[None]:
    """Note ``(what, path)`` inputs while the block runs (nested blocks add to the outer ones)."""
    added = [(what, resolved(p)) for what, p in inputs if p is not None and os.fspath(p) != ""]
    _INPUTS.extend(added)
    try:
        yield
    finally:
        for item in added:
            _INPUTS.remove(item)


def noted_inputs() -> list[tuple[str, str]]:
    """The inputs noted now, as ``(what, resolved path)``."""
    return list(_INPUTS)


def _inside(child: str, parent: str) -> bool:
    return child == parent or child.startswith(parent.rstrip(os.sep) + os.sep)


def check_overlap(target: Path, inputs: Iterable[tuple[str, Path | str]] = (), inside: bool = True) -> None:
    """Refuse a ``target`` that equals, contains or (``inside``) lies inside an input directory.

    ``inputs`` adds to the noted ones. Raises :class:`ArgumentError` naming the input.
    """
    out = resolved(target)
    for what, path in [*_INPUTS, *((w, resolved(p)) for w, p in inputs if p is not None)]:
        if out == path:
            raise ArgumentError(f"--out {target}: is the {what} {path} itself; choose another --out "
                                "(replacing it would delete an input of this command)")
        if _inside(path, out):
            raise ArgumentError(f"--out {target}: contains the {what} {path}; choose another --out "
                                "(replacing it would delete an input of this command)")
        if inside and os.path.isdir(path) and _inside(out, path):
            raise ArgumentError(f"--out {target}: lies inside the {what} {path}; choose an --out outside it "
                                "(writing there would change an input of this command)")


def name_max(parent: Path) -> int:
    """The longest file name the parent's file system takes (255 when it cannot say)."""
    try:
        return os.pathconf(parent, "PC_NAME_MAX")
    except (OSError, ValueError):
        return 255


def check_name(target: Path) -> None:
    """Refuse an output path without a name of its own, or whose siblings' names are too long."""
    raw = os.fspath(target)
    name = Path(raw).name
    if raw.strip() == "":
        raise ArgumentError("--out '': is empty; name the output to create")
    if name in ("", ".", "..") or raw.rstrip("/").endswith(("/.", "/..")) or raw.rstrip("/") in (".", ".."):
        raise ArgumentError(f"--out {raw}: names an existing directory (. or ..), not an output of its own; "
                            "give a new name, such as --out run1")
    parent = Path(raw).parent
    limit = name_max(parent if parent.is_dir() else Path("."))
    room = limit - SIBLING_EXTRA
    if len(os.fsencode(name)) > room:
        raise ArgumentError(f"--out {raw}: the name is {len(os.fsencode(name))} bytes; at most {room} fit "
                            f"(the file system takes {limit}, and the temporary sibling .NAME.partial-PID-HEX "
                            "needs the rest)")
    full = len(os.fsencode(os.path.abspath(raw))) + SIBLING_EXTRA + 64  # + room for the files inside
    if full > 4095:
        raise ArgumentError(f"--out {raw}: the path is too long ({full - SIBLING_EXTRA - 64} bytes with the "
                            "files inside; the limit is 4095)")

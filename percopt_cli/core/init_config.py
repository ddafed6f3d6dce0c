"""``percopt config init NAME DIR``: copy a shipped config into a folder, ready to edit.

Writes ``DIR/<stem>.yaml`` with its ``yaml-language-server`` schema line, the schema it
names beside it (``schema.json`` or ``sweep-schema.json``: an editor checks the file as it is
typed), and for a sweep its base experiment (``base:`` rewritten to the copy beside it). A
file that exists with other content is refused unless ``force``; one with the same content
is left as it is. Nothing is written when anything is refused.
"""

from __future__ import annotations

import re
from pathlib import Path

from percopt_cli.core.atomic import atomic_file
from percopt_cli.core.errors import ArgumentError
from percopt_cli.core.shipped import config_dir, shipped_path

__all__ = ["init_files", "write_init"]


def init_files(name: str) -> dict[str, str]:
    """File name -> text of what ``config init NAME`` writes (ConfigError listing the names for an unknown one)."""
    src = shipped_path(name)
    text = src.read_text()
    root = config_dir()
    if not name.startswith("sweeps/"):
        return {src.name: text, "schema.json": (root / "schema.json").read_text()}
    text = text.replace("$schema=../sweep-schema.json", "$schema=sweep-schema.json")
    files = {src.name: text, "sweep-schema.json": (root / "sweep-schema.json").read_text()}
    base = re.search(r"^base:\s*\.\./([\w.-]+\.yaml)\s*$", text, re.M)
    if base:
        files[src.name] = text[:base.start()] + f"base: {base.group(1)}" + text[base.end():]
        files[base.group(1)] = (root / base.group(1)).read_text()
        files["schema.json"] = (root / "schema.json").read_text()
    return files


def write_init(name: str, out_dir: Path, force: bool = False) -> list[Path]:
    """Write :func:`init_files` into ``out_dir`` (created if its parent exists); the paths written."""
    files = init_files(name)
    out_dir = Path(out_dir)
    if not out_dir.is_dir() and not out_dir.parent.is_dir():
        raise ArgumentError(f"{out_dir}: neither a directory nor in an existing one")
    if out_dir.exists() and not out_dir.is_dir():
        raise ArgumentError(f"{out_dir}: exists and is not a directory")
    clash = [out_dir / f for f, text in files.items()
             if (out_dir / f).exists() and (not (out_dir / f).is_file() or (out_dir / f).read_text() != text)]
    if clash and not force:
        raise ArgumentError(*(f"{p}: exists (with other content); pass --force to replace it" for p in clash))
    out_dir.mkdir(exist_ok=True)
    written = []
    for f, text in files.items():
        target = out_dir / f
        if target.is_file() and target.read_text() == text:
            continue
        with atomic_file(target) as tmp:
            tmp.write_text(text)
        written.append(target)
    return written

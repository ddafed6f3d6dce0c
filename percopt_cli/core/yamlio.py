"""Reading a YAML config file safely, and pydantic errors as ``FILE:LINE: path: message``."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from percopt_cli.core.errors import ConfigError
from percopt_cli.core.overrides import did_you_mean, format_loc


def _line_table(node: yaml.Node, prefix: tuple = (), table: dict | None = None) -> dict[tuple, int]:
    """Map every YAML path to its 1-based line number."""
    if table is None:
        table = {}
    table.setdefault(prefix, node.start_mark.line + 1)
    if isinstance(node, yaml.MappingNode):
        for knode, vnode in node.value:
            key = knode.value
            table[prefix + (key,)] = knode.start_mark.line + 1
            _line_table(vnode, prefix + (key,), table)
            table[prefix + (key,)] = knode.start_mark.line + 1
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            table[prefix + (i,)] = item.start_mark.line + 1
            _line_table(item, prefix + (i,), table)
    return table


def _num(value: Any) -> str:
    """A number as a user wrote it: 0 rather than 0.0."""
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return str(int(value))
    return _short(value)


def _short(value: Any) -> str:
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)  # inf, -inf, nan (JSON would say Infinity)
    text = json.dumps(value, default=str) if not isinstance(value, str) else value
    return text if len(text) <= 60 else text[:57] + "..."


def format_validation_error(
    exc: ValidationError,
    source: str | None = None,
    lines: dict[tuple, int] | None = None,
    overridden: set[tuple] | None = None,
    model: Any = None,
) -> list[str]:
    """Turn a pydantic ValidationError into ``FILE:LINE: path: message`` lines (``model``:
    the validated class, for "did you mean" on an unknown key)."""
    out = []
    seen = set()
    for err in exc.errors(include_url=False):
        loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p in ("disc", "polygon", "enclosure")))
        path = format_loc(loc)
        msg = err["msg"]
        typ = err["type"]
        if typ == "extra_forbidden":
            msg = "unknown key" + did_you_mean(model, tuple(err["loc"]))
        elif typ == "missing":
            msg = "required key is missing"
        elif typ == "value_error":
            msg = msg.removeprefix("Value error, ")
        elif typ == "finite_number":
            msg = f"must be a finite number (got {_short(err.get('input'))})"
        elif typ == "union_tag_invalid":
            msg = f"unknown kind {_short(err.get('input', {}).get('kind') if isinstance(err.get('input'), dict) else err.get('input'))}; expected one of disc, polygon, enclosure"
        elif typ in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
            ctx = err.get("ctx", {})
            op = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<", "less_than_equal": "<="}[typ]
            limit = next(iter(ctx.values())) if ctx else "?"
            msg = f"must be {op} {_num(limit)} (got {_num(err.get('input'))})"
        elif "input" in err and typ not in ("model_type", "dict_type"):
            msg = f"{msg} (got {_short(err['input'])})"
        place = ""
        # An error at or below an overridden path, or on a section an override changed
        # (a model-level check of that section), is the override's.
        if overridden and any(loc[: len(o)] == o or (loc and o[: len(loc)] == loc) for o in overridden):
            place = "--set: "
        elif source is not None:
            line = None
            if lines:
                for n in range(len(loc), -1, -1):
                    if loc[:n] in lines:
                        line = lines[loc[:n]]
                        break
            place = f"{source}:{line}: " if line else f"{source}: "
        text = f"{place}{path or '(top level)'}: {msg}"
        if text not in seen:
            seen.add(text)
            out.append(text)
    return out


MAX_BYTES = 4 * 1024 * 1024
"""A config (or sweep) file larger than this is refused unread (the shipped ones are a few KB)."""
MAX_DEPTH = 64
"""Deepest nesting of mappings and lists (the shipped configs nest 6 deep)."""
MAX_NODES = 200_000
"""Most YAML nodes the document may expand to, aliases counted at every use (a "billion
laughs" file of 272 bytes expands to 10^9)."""


def _read_capped(path: Path) -> str:
    """The file's text, read at most :data:`MAX_BYTES` + 1 bytes (``/dev/zero`` ends too)."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config file ({exc.__class__.__name__}: {exc})") from None
    if len(raw) > MAX_BYTES:
        raise ConfigError(f"{path}: is larger than {MAX_BYTES // 2**20} MiB, not a config file")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: cannot read config file ({exc.__class__.__name__}: {exc})") from None


def _check_depth(path: Path, text: str, loader: type) -> None:
    """Refuse nesting deeper than :data:`MAX_DEPTH` from the event stream (no recursion)."""
    depth = 0
    for ev in yaml.parse(text, Loader=loader):
        if isinstance(ev, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
            depth += 1
            if depth > MAX_DEPTH:
                raise ConfigError(f"{path}:{ev.start_mark.line + 1}: nested more than {MAX_DEPTH} levels deep; "
                                  "a config nests a few levels")
        elif isinstance(ev, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
            depth -= 1


def _check_nodes(path: Path, root: yaml.Node) -> None:
    """Refuse a document whose aliases expand past :data:`MAX_NODES`, or refer to themselves,
    and a mapping with a key twice (naming both lines); the node graph is walked once."""
    size: dict[int, int] = {}
    busy: set[int] = set()

    def walk(node: yaml.Node) -> int:
        key = id(node)
        if key in size:
            return size[key]
        if key in busy:
            raise ConfigError(f"{path}:{node.start_mark.line + 1}: an alias refers to the node that contains it")
        busy.add(key)
        n = 1
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, int] = {}
            for k, v in node.value:
                if isinstance(k, yaml.ScalarNode) and k.tag != "tag:yaml.org,2002:merge":
                    if (k.tag, k.value) in seen:  # the tag too: 1 and "1" are two keys
                        raise ConfigError(f"{path}:{k.start_mark.line + 1}: duplicate key {_short(k.value)} "
                                          f"(first at line {seen[k.tag, k.value]}); keep one")
                    seen[k.tag, k.value] = k.start_mark.line + 1
                n += walk(k) + walk(v)
        elif isinstance(node, yaml.SequenceNode):
            n += sum(walk(item) for item in node.value)
        busy.discard(key)
        size[key] = n
        if n > MAX_NODES:
            raise ConfigError(f"{path}:{node.start_mark.line + 1}: its aliases expand to more than "
                              f"{MAX_NODES:,} values (a config has a few hundred)")
        return n

    walk(root)


def read_yaml(path: Path) -> tuple[Any, dict[tuple, int]]:
    """Read a YAML file safely; returns the data and its line table. Raises ConfigError.

    Bounded for any input: at most :data:`MAX_BYTES` read, :data:`MAX_DEPTH` levels,
    :data:`MAX_NODES` values with aliases expanded; duplicate keys are an error.
    """
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"{path}: config file not found")
    if path.is_dir():
        raise ConfigError(f"{path}: is a directory, not a config file")
    text = _read_capped(path)
    # libyaml's parser where PyYAML has it (3-10x faster; the same safe constructors and marks)
    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    try:
        _check_depth(path, text, loader)
        node = yaml.compose(text, Loader=loader)
        if node is not None:
            _check_nodes(path, node)
        data = yaml.load(text, Loader=loader)  # noqa: S506 - a safe loader (CSafeLoader or SafeLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        where = f":{mark.line + 1}:{mark.column + 1}" if mark else ""
        raise ConfigError(f"{path}{where}: YAML syntax error: {exc.problem}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: YAML error: {exc}") from None
    except (ValueError, OverflowError, RecursionError) as exc:  # a 5000-digit integer, say
        why = ("an integer has more than 4300 digits" if "integer string conversion" in str(exc)
               else one_line_text(exc))
        raise ConfigError(f"{path}: a value cannot be read ({why})") from None
    lines = _line_table(node) if node is not None else {}
    return data, lines


def one_line_text(exc: BaseException) -> str:
    """An exception as a short single line."""
    text = " ".join(str(exc).split())
    return text if len(text) <= 200 else text[:197] + "..."

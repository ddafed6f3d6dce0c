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


def read_yaml(path: Path) -> tuple[Any, dict[tuple, int]]:
    """Read a YAML file safely; returns the data and its line table. Raises ConfigError."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"{path}: config file not found")
    if path.is_dir():
        raise ConfigError(f"{path}: is a directory, not a config file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read config file ({exc.__class__.__name__}: {exc})") from None
    # libyaml's parser where PyYAML has it (3-10x faster; the same safe constructors and marks)
    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    try:
        node = yaml.compose(text, Loader=loader)
        data = yaml.load(text, Loader=loader)  # noqa: S506 - a safe loader (CSafeLoader or SafeLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        where = f":{mark.line + 1}:{mark.column + 1}" if mark else ""
        raise ConfigError(f"{path}{where}: YAML syntax error: {exc.problem}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: YAML error: {exc}") from None
    lines = _line_table(node) if node is not None else {}
    return data, lines

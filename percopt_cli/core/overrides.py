"""The ``--set section.key=value`` grammar: dotted paths, parsing and applying to raw data."""

from __future__ import annotations

import re
from typing import Any

import yaml

from percopt_cli.core.errors import ConfigError

_INDEX = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")


def _split_path(path: str) -> list[str | int]:
    parts: list[str | int] = []
    for token in path.split("."):
        m = _INDEX.match(token)
        if not m:
            raise ValueError(f"'{path}' is not a dotted config path like section.key or list[0].key")
        parts.append(m.group(1))
        for idx in re.findall(r"\[(\d+)\]", m.group(2)):
            parts.append(int(idx))
    return parts


def format_loc(loc: tuple[Any, ...] | list[Any]) -> str:
    """('scene', 'obstacles', 1, 'radius') -> 'scene.obstacles[1].radius'."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


def parse_overrides(overrides: list[str] | tuple[str, ...] | None) -> list[tuple[str, list[str | int], Any]]:
    """Parse ``--set section.key=value`` items; the value is parsed as YAML."""
    parsed = []
    problems = []
    for item in overrides or ():
        if "=" not in item:
            problems.append(f"--set {item}: expected section.key=value")
            continue
        key, raw = item.split("=", 1)
        key = key.strip()
        try:
            parts = _split_path(key)
        except ValueError as exc:
            problems.append(f"--set {item}: {exc}")
            continue
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError as exc:
            problems.append(f"--set {item}: value is not valid YAML ({str(exc).splitlines()[0]})")
            continue
        parsed.append((key, parts, value))
    if problems:
        raise ConfigError(*problems)
    return parsed


def apply_overrides(data: dict[str, Any], overrides: list[tuple[str, list[str | int], Any]]) -> None:
    """Set each override's value in the raw config mapping (creating mappings as needed)."""
    problems = []
    for key, parts, value in overrides:
        node: Any = data
        try:
            for i, part in enumerate(parts[:-1]):
                nxt = parts[i + 1]
                if isinstance(part, int):
                    if not isinstance(node, list) or part >= len(node):
                        raise KeyError(f"index [{part}] is out of range")
                    node = node[part]
                else:
                    if not isinstance(node, dict):
                        raise KeyError(f"'{part}' is not inside a mapping")
                    if part not in node or node[part] is None:
                        node[part] = [] if isinstance(nxt, int) else {}
                    node = node[part]
            last = parts[-1]
            if isinstance(last, int):
                if not isinstance(node, list) or last >= len(node):
                    raise KeyError(f"index [{last}] is out of range")
                node[last] = value
            else:
                if not isinstance(node, dict):
                    raise KeyError(f"'{last}' is not inside a mapping")
                node[last] = value
        except KeyError as exc:
            problems.append(f"--set {key}: {exc.args[0]}")
    if problems:
        raise ConfigError(*problems)


def _model_at(model: Any, loc: tuple) -> Any:
    """The pydantic model that holds the last key of ``loc`` (an error's location, union tags
    included), walking ``model``'s field annotations; None where the walk cannot follow."""
    import typing

    from pydantic import BaseModel

    def models(tp: Any) -> list:
        """Every model class an annotation can hold (inside Optional, list, dict, tuple, Annotated, Union)."""
        if isinstance(tp, type) and issubclass(tp, BaseModel):
            return [tp]
        return [m for a in typing.get_args(tp) for m in models(a)]

    here: list = [model]
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        tagged = [m for m in here if getattr(m.model_fields.get("kind"), "default", None) == part]
        if tagged:
            here = tagged
            continue
        nxt = [c for m in here if part in m.model_fields for c in models(m.model_fields[part].annotation)]
        if not nxt:
            return None
        here = nxt
    return here[0] if len(here) == 1 else None


def did_you_mean(model: Any, loc: tuple) -> str:
    """``"; did you mean 'radius'?"`` for an unknown key at ``loc`` close to a key of its
    section (difflib), else ``""``."""
    import difflib

    if model is None or not loc or not isinstance(loc[-1], str):
        return ""
    holder = _model_at(model, tuple(loc))
    if holder is None:
        return ""
    close = difflib.get_close_matches(loc[-1], list(holder.model_fields), n=1, cutoff=0.6)
    return f"; did you mean '{close[0]}'?" if close else ""

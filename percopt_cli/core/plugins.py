"""User code named in a config: ``'package.module:function'`` factories (``plant.factory``, ``perception.factory``).

A config that names a factory runs that code when the experiment is built (docs/api.md
says so plainly). :func:`load_factory` imports it and turns every failure -- a module that
does not import, a missing attribute, something that is not callable -- into one
:class:`~percopt_cli.core.errors.ConfigError` line that names the config field.
:func:`check_members` checks that the object a factory returned has a protocol's members.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable
from typing import Any

from percopt_cli.core.errors import ConfigError

__all__ = ["load_factory", "call_factory", "check_members"]


def load_factory(spec: str, where: str) -> Callable[..., Any]:
    """The callable ``spec`` (``'package.module:function'``) names; ``where`` is the config field, for messages."""
    module_name, _, attr = spec.partition(":")
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # noqa: BLE001 - whatever the user's module raises on import is bad input
        raise ConfigError(f"{where}: cannot import {module_name!r} ({type(exc).__name__}: {exc})") from None
    fn = getattr(module, attr, None)
    if fn is None:
        raise ConfigError(f"{where}: module {module_name!r} has no attribute {attr!r}")
    if not callable(fn):
        raise ConfigError(f"{where}: {spec} is not callable (it is a {type(fn).__name__})")
    return fn


def call_factory(spec: str, where: str, *args: Any, **params: Any) -> Any:
    """Load and call a factory; an exception inside it is bad input naming the factory."""
    fn = load_factory(spec, where)
    try:
        return fn(*args, **params)
    except TypeError as exc:
        raise ConfigError(f"{where}: {spec} cannot be called with these parameters ({exc})") from None
    except Exception as exc:  # noqa: BLE001 - the user's code failed: report it as one line
        raise ConfigError(f"{where}: {spec} raised {type(exc).__name__}: {exc}") from None


def check_members(obj: Any, members: Iterable[str], where: str, what: str) -> None:
    """Raise ConfigError naming every member of ``members`` that ``obj`` lacks."""
    missing = [m for m in members if not hasattr(obj, m)]
    if missing:
        raise ConfigError(f"{where}: the object it returned ({type(obj).__name__}) is not {what}: it lacks "
                          + ", ".join(missing))

"""Theorem 1 without its constants: :class:`UncertifiedReport`, what ``pc.bounds`` returns instead of raising.

A user's plant without ``constants()`` (or with some missing) leaves Theorem 1's plant
constants unknown; ``pc.bounds(cfg, derive=True)`` then returns this report: no variant
certified, and each missing constant named with how to give it (``bounds.constants.NAME``
in the config, or ``constants()`` of the plant). It reads like a
:class:`~percopt_cli.control.bounds.BoundReport` where a caller looks first: ``certified``,
``variants[name].certified`` and ``.reason``, ``verdict_lines()``, ``to_dict()``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

__all__ = ["UncertifiedVariant", "UncertifiedReport", "from_problems", "VARIANT_NAMES"]

VARIANT_NAMES = ("printed", "corrected", "tight")


@dataclass(frozen=True)
class UncertifiedVariant:
    """A variant that could not be evaluated: every number None, ``reason`` says what is missing."""

    name: str
    reason: str
    certified: bool = False
    rho: float | None = None
    asymptotic: float | None = None
    bound: Any = None


@dataclass(frozen=True)
class UncertifiedReport:
    """Theorem 1 not evaluated: ``missing`` constants (names), ``problems`` (one line each: what to give)."""

    missing: tuple[str, ...]
    problems: tuple[str, ...]
    selected: str = "all"

    certified = False

    def __repr__(self) -> str:
        return f"<UncertifiedReport: Theorem 1 not evaluated, missing {', '.join(self.missing) or '?'}>"

    @property
    def variants(self) -> dict[str, UncertifiedVariant]:
        reason = f"not evaluated: missing {', '.join(self.missing)}"
        return {n: UncertifiedVariant(n, reason) for n in VARIANT_NAMES}

    def verdict_lines(self) -> list[str]:
        return list(self.problems)

    def to_dict(self) -> dict[str, Any]:
        return {"variant": self.selected, "certified": False, "missing": list(self.missing),
                "problems": list(self.problems)}


def from_problems(problems: tuple[str, ...], selected: str = "all") -> UncertifiedReport | None:
    """The report for resolve_inputs' problems when every one is a missing constant
    (``bounds.constants.NAME: ...``), else None (other bad input stays an error)."""
    names = [re.match(r"bounds\.constants\.(\w+):", p) for p in problems]
    if not problems or not all(names):
        return None
    return UncertifiedReport(missing=tuple(dict.fromkeys(m.group(1) for m in names)), problems=tuple(problems),
                             selected=selected)

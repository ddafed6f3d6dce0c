"""Short ``repr`` for result objects: a notebook shows what a result is, not every array in it.

:func:`short_repr` summarises a dataclass's fields: arrays by shape and dtype, mappings and
sequences by length, nested results by class name, scalars and short strings as they are; the
whole stays under :data:`LIMIT` characters. A class opts in with ``__repr__ = short_repr``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

__all__ = ["short_repr", "summary_of", "LIMIT"]

LIMIT = 400
"""The longest repr :func:`short_repr` gives, in characters."""


def summary_of(value: Any) -> str:
    """One value in a few characters."""
    if isinstance(value, np.ndarray):
        return f"array{list(value.shape)} {value.dtype}"
    if isinstance(value, (bool, int, float, np.generic)) or value is None:
        return repr(value.item() if isinstance(value, np.generic) else value)
    if isinstance(value, str):
        return repr(value if len(value) <= 40 else value[:37] + "...")
    if isinstance(value, dict):
        return f"{{{len(value)} keys}}"
    if isinstance(value, (list, tuple)):
        return f"{type(value).__name__}[{len(value)}]"
    return f"<{type(value).__name__}>"


def short_repr(self: Any) -> str:
    """``ClassName(field=summary, ...)`` over the dataclass fields shown in its repr, at most :data:`LIMIT` chars."""
    fields = [f.name for f in dataclasses.fields(self) if f.repr] if dataclasses.is_dataclass(self) else \
        sorted(k for k in vars(self) if not k.startswith("_"))
    parts = []
    for name in fields:
        parts.append(f"{name}={summary_of(getattr(self, name, None))}")
    text = f"{type(self).__name__}({', '.join(parts)})"
    return text if len(text) <= LIMIT else text[: LIMIT - 4] + "...)"

"""The base of every config section and the small types the sections share."""

from __future__ import annotations

import json
import re
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

Vec2 = tuple[float, float]
Channel = Annotated[int, Field(ge=0, le=255)]  # a colour channel of an 8-bit image


class Section(BaseModel):
    """Base of every config section: unknown keys are errors, values validated on assignment.

    Every float field, in tuples and lists too, rejects NaN and +-inf (``allow_inf_nan``):
    one rule for the whole file, so a new field cannot forget it. A field that accepts
    them would say so with ``Annotated[float, pydantic.AllowInfNan(True)]`` (none does);
    tests/test_config_numbers.py walks the schema and proves every float field is covered.
    """

    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False, allow_inf_nan=False)


_FACTORY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*:[A-Za-z_][A-Za-z0-9_]*$")


def _factory_spec(v: str | None) -> str | None:
    if v is not None and not _FACTORY.match(v):
        raise ValueError(f"must be 'package.module:function' (got {json.dumps(v)[:80]})")
    return v

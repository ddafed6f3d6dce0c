"""Placeholder registration; replaced by the issue that implements this command."""

from __future__ import annotations

from ..errors import PercoptError


def main() -> None:
    """Not implemented yet."""
    raise PercoptError("this command is not implemented yet")

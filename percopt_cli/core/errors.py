"""Error kinds of percopt.

Every failure a user can cause is a :class:`PercoptError`; the CLI layer turns it into
one line per problem and exit code 2 (bad input) or 1 (a negative verdict).
"""

from __future__ import annotations


class PercoptError(Exception):
    """Base of every error percopt reports to a user; ``problems`` holds one line each."""

    exit_code = 2

    def __init__(self, *problems: str) -> None:
        if not problems:
            problems = ("unknown error",)
        self.problems = tuple(str(p) for p in problems)
        super().__init__("\n".join(self.problems))


class ConfigError(PercoptError):
    """An experiment or sweep file, or a ``--set`` override, is invalid."""


class DataError(PercoptError):
    """A dataset, log or other input file is missing, corrupt or inconsistent."""


class ModelError(PercoptError):
    """A model directory is incomplete, incompatible or unsafe to load."""


class SimulationError(PercoptError):
    """A simulation cannot run with the given inputs (raised before any output exists)."""


class ArgumentError(PercoptError):
    """A command-line argument is invalid."""


class ResourceError(PercoptError):
    """A job needs more memory or disk than the machine has (raised before it allocates or writes)."""


class BusyError(ArgumentError):
    """Another percopt process is writing the same output right now."""


class Verdict(PercoptError):
    """The job ran and its verdict is negative (exit code 1): not an input error."""

    exit_code = 1

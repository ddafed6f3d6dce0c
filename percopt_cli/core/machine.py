"""What this machine is: the CPU's model name and feature flags (``/proc/cpuinfo``).

Benchmarks print the model with their figures; ``perception.backend: auto`` keys its
decision by both and refuses bf16 without the flags that make it fast.
"""

from __future__ import annotations

import platform
from pathlib import Path

__all__ = ["cpu_model", "cpu_flags"]


def _cpuinfo(field: str) -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(field):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def cpu_model() -> str:
    """The CPU's model name (``platform.processor()`` where /proc/cpuinfo is not there)."""
    return _cpuinfo("model name") or platform.processor() or platform.machine() or "unknown CPU"


def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (empty where they cannot be read)."""
    return frozenset((_cpuinfo("flags") or "").split())

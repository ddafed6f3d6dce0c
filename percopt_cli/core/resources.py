"""What a job needs (memory, disk) before it starts, and what the machine has.

Every command whose memory or output grows with its config (``simulate``, ``sweep``,
``gen-data``, ``train``, ``evaluate``) adds up its needs before it allocates or writes,
and :func:`check` refuses a job that cannot fit with one line per resource::

    error: simulate needs about 2.2 TiB of memory for 100,000 episodes x 1,000,001 samples
    (21 GiB available); lower --episodes or simulation.horizon

A :class:`Footprint` is a list of :class:`Part` s, each with the setting that shrinks it,
so the message names the settings of the parts that dominate. Each footprint lives beside
what it sizes: :mod:`percopt_cli.runs.footprint` (a run, a sweep),
:mod:`percopt_cli.io.dataset_footprint` (gen-data), :mod:`percopt_cli.perception.footprint`
(train), :mod:`percopt_cli.perception.evaluate` (evaluate),
:mod:`percopt_cli.imaging.footprint` (a renderer's set-up); tests/test_resources.py checks
them against the arrays' ``nbytes``, ``tracemalloc`` peaks and the files of small runs.
Memory is a hard limit (what the kernel reports available, within a cgroup's limit);
disk is soft (a shared volume's free space changes), so it can be skipped with
``--no-space-check``.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from percopt_cli.core.errors import ResourceError

__all__ = ["Part", "Footprint", "available_memory", "free_disk", "format_bytes", "check", "FIXED"]

FIXED = 16 << 20  # a job's fixed overhead: the scene, the log writer's chunk and buffers

SPACE_HINT = "or pass --no-space-check if that space will be free by then (disk on a shared volume is a soft limit)"


@dataclass(frozen=True)
class Part:
    """One item of a job's footprint: what it is, its size in bytes, and what shrinks it."""

    name: str
    nbytes: int
    fix: str


@dataclass(frozen=True)
class Footprint:
    """What a job needs: ``memory`` and ``disk`` parts, the job in words, where it writes."""

    command: str
    job: str
    memory: tuple[Part, ...]
    disk: tuple[Part, ...] = ()
    disk_at: Path | None = None

    @property
    def memory_bytes(self) -> int:
        return sum(p.nbytes for p in self.memory)

    @property
    def disk_bytes(self) -> int:
        return sum(p.nbytes for p in self.disk)


# --------------------------------------------------------------------------- the machine


def _cgroup_room() -> int | None:
    """Bytes the cgroup (v2 or v1) of this process may still allocate, or None without a limit."""
    for limit_f, usage_f in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                             ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                              "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            limit = open(limit_f).read().strip()
            usage = int(open(usage_f).read().strip())
        except (OSError, ValueError):
            continue
        if limit.isdigit() and int(limit) < (1 << 60):
            return max(0, int(limit) - usage)
    return None


def available_memory() -> int:
    """Bytes of memory a new allocation can get without swapping: the kernel's
    ``MemAvailable`` (psutil), within the cgroup's limit where there is one."""
    try:
        import psutil

        room = int(psutil.virtual_memory().available)
    except Exception:  # noqa: BLE001 - psutil missing or unsupported here: ask POSIX
        room = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    cg = _cgroup_room()
    return room if cg is None else min(room, cg)


def free_disk(path: str | Path) -> int:
    """Free bytes on the volume that holds ``path`` (or its nearest existing parent)."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return int(shutil.disk_usage(p).free)


def format_bytes(n: float) -> str:
    """``2.2 TiB``, ``21 GiB``, ``512 MiB``, ``3.0 KiB``, ``12 B``: binary units, two significant figures."""
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB", "ZiB"):
        if abs(n) < 1024 or unit == "ZiB":
            if unit == "B":
                return f"{int(n)} B"
            return f"{n:.1f} {unit}" if abs(n) < 9.95 else f"{n:,.0f} {unit}"
        n /= 1024
    raise AssertionError("unreachable")  # pragma: no cover


def _fixes(parts: Iterable[Part]) -> str:
    """The fixes of the parts that make at least a tenth of the total, largest first, once each."""
    parts = sorted(parts, key=lambda p: -p.nbytes)
    total = sum(p.nbytes for p in parts) or 1
    out: list[str] = []
    for p in parts:
        if p.fix and p.nbytes >= total / 10 and not any(p.fix in f for f in out):
            out.append(p.fix)
    return "; or ".join(out) if out else "make the job smaller"


def check(fp: Footprint, *, space_check: bool = True, memory: int | None = None, disk: int | None = None,
          memory_is: str = "available") -> None:
    """Refuse ``fp`` when it needs more memory than is available, or more disk than is free.

    ``memory`` and ``disk`` replace what the machine reports (a worker's memory limit, a
    test; ``memory_is`` then says what it is). Raises :class:`ResourceError` with one line
    per resource that does not fit.
    """
    problems = []
    have = available_memory() if memory is None else int(memory)
    need = fp.memory_bytes
    if need > have:
        problems.append(f"{fp.command} needs about {format_bytes(need)} of memory for {fp.job} "
                        f"({format_bytes(have)} {memory_is}); {_fixes(fp.memory)}")
    if space_check and fp.disk and fp.disk_at is not None:
        free = free_disk(fp.disk_at) if disk is None else int(disk)
        need = fp.disk_bytes
        if need > free:
            where = Path(fp.disk_at).absolute().parent
            problems.append(f"{fp.command} needs about {format_bytes(need)} of disk in {where} for {fp.job} "
                            f"({format_bytes(free)} free there); {_fixes(fp.disk)}, {SPACE_HINT}")
    if problems:
        raise ResourceError(*problems)

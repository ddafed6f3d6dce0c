"""Where numba keeps the compiled kernels: numba's own choice, or a folder of ours when it has none.

numba caches a ``cache=True`` function in the first writable folder of: ``NUMBA_CACHE_DIR``
(when set), the ``__pycache__`` folder beside the module, numba's per-user cache folder.
When none is writable (a read-only install and a read-only home, as in some containers),
numba refuses to define the function: importing the kernel modules fails ("cannot cache
function ...: no locator available"). :func:`ensure`, run by the package's ``__init__``
before any kernel module imports numba, then points ``NUMBA_CACHE_DIR`` at a per-user
folder in the system's temporary directory, so the commands work (and compile again when
that folder is cleared). Nothing is changed when numba has a place of its own, or when
numba was imported before percopt (it has read its configuration by then).
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

__all__ = ["ensure", "user_cache_dir"]


def _writable(folder: Path) -> bool:
    """Whether a file can be created in ``folder`` (created if missing), as numba checks its cache folders."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError:
        return False
    return True


def user_cache_dir() -> Path:
    """numba's per-user cache folder (its ``AppDirs(appname="numba", appauthor=False).user_cache_dir``)."""
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Caches" / "numba"
    if sys.platform == "win32":
        return Path(os.environ.get("LOCALAPPDATA") or Path.home()) / "numba" / "Cache"
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "numba"


def ensure(package_dir: Path | None = None) -> str | None:
    """Set ``NUMBA_CACHE_DIR`` when numba would find no writable folder for the kernels' cache.

    Returns the folder it set, or None when it changed nothing (``NUMBA_CACHE_DIR`` given,
    the package's ``__pycache__`` or numba's user folder writable, or numba already imported).
    """
    if os.environ.get("NUMBA_CACHE_DIR") or "numba" in sys.modules:
        return None
    here = (package_dir or Path(__file__).resolve().parent) / "__pycache__"
    if _writable(here) or _writable(user_cache_dir()):
        return None
    user = os.getuid() if hasattr(os, "getuid") else os.environ.get("USERNAME", "user")
    fallback = Path(tempfile.gettempdir()) / f"percopt-numba-cache-{user}"
    os.environ["NUMBA_CACHE_DIR"] = str(fallback)
    return str(fallback)

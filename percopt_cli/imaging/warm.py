"""Compile the renderer's kernels once, as a step of its own: ``python -m percopt_cli.imaging.warm``.

numba compiles each kernel (:mod:`.kernels`, :mod:`.fx_kernels`, :mod:`.codec`) on its
first call on a machine and caches the machine code on disk (``cache=True``); later
processes load it in about a second. Where the cache goes is numba's choice: the
``__pycache__`` folder beside each module, numba's user cache directory when that folder
is not writable (a system-wide ``pip install``), or ``NUMBA_CACHE_DIR`` when it is set.
The cache is per source tree and per CPU, and a changed module is compiled again.

This module makes the first call deliberate, so that no timed work pays for it:

* :func:`warm` draws a block of images of every preset (:data:`PRESETS`), which compiles
  (or loads) every kernel those pipelines call; ``make install`` runs it.
* :func:`prepare` does the same for one renderer's pipeline (a configuration with effects
  switched on or off beyond the presets may need more); ``percopt gen-data`` and
  ``percopt simulate`` call it before they start their clocks.
* :class:`CompileWatch` tells whether, and for how long, numba compiled inside a block of
  work (numba's documented event API, :mod:`numba.core.event`: one ``numba:compile``
  event per compilation), so that the CLI shows "compiling kernels (first use on this
  machine)" only when it happens.

Nothing here prints except :func:`main`.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numba.core import event

from percopt_cli.core.config import ExperimentConfig

__all__ = ["PRESETS", "WARM_IMAGES", "CompileWatch", "Warmed", "prepare", "warm", "main"]

PRESETS = ("paper", "realistic", "hard")
"""The presets whose kernels :func:`warm` compiles (``render.difficulty``)."""

WARM_IMAGES = 256
"""Images drawn per pipeline: enough that every effect's kernel runs (an occlusion bridge
has probability 0.05 per image; the draws are seeded, so the same kernels run every time)."""


@dataclass(frozen=True)
class Warmed:
    """What a warm-up did: ``compiled`` numba compilations (0: every kernel came from the cache) in ``seconds``."""

    compiled: int
    seconds: float


class CompileWatch(event.Listener):
    """Count the numba compilations inside a ``with`` block; ``on_first()`` is called when the first one starts.

    Nested compilations (a kernel's helpers, numba's own implementations) are counted too.
    After the block, :attr:`result` holds the count and the block's wall time.
    """

    def __init__(self, on_first: Callable[[], None] | None = None) -> None:
        self._on_first = on_first
        self.compiled = 0
        self.result: Warmed | None = None

    def on_start(self, ev: event.Event) -> None:
        self.compiled += 1
        if self.compiled == 1 and self._on_first is not None:
            self._on_first()

    def on_end(self, ev: event.Event) -> None:
        pass

    def __enter__(self) -> CompileWatch:
        self._t0 = time.perf_counter()
        event.register("numba:compile", self)
        return self

    def __exit__(self, *exc) -> None:
        event.unregister("numba:compile", self)
        self.result = Warmed(self.compiled, time.perf_counter() - self._t0)


def _states(renderer, n: int) -> np.ndarray:
    """``n`` seeded states spread over the camera view (positions and headings)."""
    a0, a1, b0, b1 = renderer.camera.bounds
    rng = np.random.default_rng(0)
    return np.column_stack([rng.uniform(a0, a1, n), rng.uniform(b0, b1, n), rng.uniform(-np.pi, np.pi, n)])


def prepare(renderer, on_compile: Callable[[], None] | None = None, n: int = WARM_IMAGES) -> Warmed:
    """Compile (or load from numba's cache) the kernels of ``renderer``'s pipeline by drawing ``n`` images.

    The images are drawn with a generator of their own and thrown away: nothing the
    caller draws afterwards changes. ``on_compile()`` is called when the first compilation
    starts (not at all when every kernel is in the cache).
    """
    with CompileWatch(on_compile) as watch:
        renderer.render(_states(renderer, n), np.random.default_rng(1))
    return watch.result


def warm(presets: tuple[str, ...] = PRESETS, on_compile: Callable[[], None] | None = None) -> Warmed:
    """:func:`prepare` for the default experiment at each of ``presets``: every kernel they use, compiled once."""
    from percopt_cli.imaging.render import Renderer

    with CompileWatch(on_compile) as watch:
        for preset in presets:
            cfg = ExperimentConfig()
            cfg.render.difficulty = preset
            prepare(Renderer.from_config(cfg))
    return watch.result


def main(argv: list[str] | None = None) -> int:
    """``python -m percopt_cli.imaging.warm``: compile the kernels of every preset, saying how long it took."""
    args = sys.argv[1:] if argv is None else argv
    if args:
        print("usage: python -m percopt_cli.imaging.warm  (compiles the renderer's kernels for "
              + ", ".join(PRESETS) + ")", file=sys.stderr)
        return 2

    def started() -> None:
        print("compiling the renderer's kernels (first use on this machine) ...", flush=True)

    done = warm(on_compile=started)
    if done.compiled:
        print(f"compiled the kernels of the {', '.join(PRESETS)} presets in {done.seconds:.1f} s "
              f"({done.compiled} numba compilations); later runs load them from numba's cache")
    else:
        print(f"the kernels of the {', '.join(PRESETS)} presets are compiled already "
              f"(loaded from numba's cache in {done.seconds:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

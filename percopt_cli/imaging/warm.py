"""Compile the renderer's kernels as a step of its own: ``python -m percopt_cli.imaging.warm``.

numba compiles each kernel (:mod:`.kernels`, :mod:`.fx_kernels`) on its first call on a
machine and caches the machine code on disk (``cache=True``); later processes load it in
about a second. :func:`prepare` makes that first call deliberate: it draws a few images
with a renderer's pipeline, so that every kernel the pipeline runs is compiled (or loaded)
before a job starts its clock; :func:`warm` does it for every preset (``make install``).
:class:`CompileWatch` tells whether numba compiled inside a block (numba's event API,
:mod:`numba.core.event`: one ``numba:compile`` event per compilation), so that the CLI says
"compiling kernels" only when it happens. Nothing here prints except :func:`main`.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numba.core import event

__all__ = ["PRESETS", "Warmed", "CompileWatch", "prepare", "warm", "main"]

PRESETS = ("paper", "realistic", "hard")
WARM_IMAGES = 8
"""Images :func:`prepare` draws: every kernel runs on every block, whatever its size."""


@dataclass(frozen=True)
class Warmed:
    """How many numba compilations a warm-up ran (0: everything came from the cache) and its wall seconds."""

    compiled: int
    seconds: float


class CompileWatch(event.Listener):
    """Count the numba compilations inside a ``with`` block; ``on_first()`` is called when the first one starts.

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

    ``on_compile()`` is called when the first compilation starts (not at all when every
    kernel is in the cache). The renderer's later images do not depend on this call.
    """
    with CompileWatch(on_compile) as watch:
        renderer.render(_states(renderer, n), np.random.default_rng(0))
    return watch.result


def warm(presets: tuple[str, ...] = PRESETS, on_compile: Callable[[], None] | None = None) -> Warmed:
    """:func:`prepare` for the default experiment at each of ``presets``: every kernel they use, compiled once."""
    from percopt_cli.core.config import ExperimentConfig
    from percopt_cli.imaging.render import Renderer

    t0, compiled = time.perf_counter(), 0
    for preset in presets:
        cfg = ExperimentConfig()
        cfg.render.difficulty = preset
        compiled += prepare(Renderer.from_config(cfg), on_compile).compiled
        on_compile = None  # said once
    return Warmed(compiled, time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    """``python -m percopt_cli.imaging.warm``: compile the kernels of every preset, saying how long it took."""
    args = sys.argv[1:] if argv is None else argv
    if args:
        print("usage: python -m percopt_cli.imaging.warm  (compiles the renderer's kernels for "
              + ", ".join(PRESETS) + ")", file=sys.stderr)
        return 2
    done = warm(on_compile=lambda: print("compiling the renderer's kernels (first use on this machine) ...",
                                         flush=True))
    if done.compiled:
        print(f"compiled the kernels of the {', '.join(PRESETS)} presets in {done.seconds:.1f} s "
              f"({done.compiled} numba compilations); later runs load them from numba's cache")
    else:
        print(f"the kernels of the {', '.join(PRESETS)} presets are compiled already "
              f"(loaded from numba's cache in {done.seconds:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

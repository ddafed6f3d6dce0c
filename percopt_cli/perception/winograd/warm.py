"""Compile (or load) the winograd backend's loops: ``python -m percopt_cli.perception.winograd.warm``.

``make install`` runs it after the renderer's kernels (``percopt_cli.imaging.warm``), so a
first ``percopt simulate`` with auto does not compile them (about 2.5 s on one core).
It runs a freshly built ``default``-preset network on two blank images: the compiled
loops' types do not depend on the image size or the weights.
"""

from __future__ import annotations

import sys

import numpy as np

__all__ = ["warm", "main"]


def warm():
    """Run the loops once; returns :class:`percopt_cli.imaging.warm.Warmed` (compilations, seconds)."""
    from percopt_cli.imaging.warm import CompileWatch
    from percopt_cli.perception.model import PRESETS, Architecture, build_model
    from percopt_cli.perception.winograd.net import WinogradNet

    net = WinogradNet(build_model(Architecture(**PRESETS["default"], image_size=64)).eval())
    with CompileWatch() as watch:
        net.features(np.zeros((2, 64, 64, 3), np.uint8), 1)
    return watch.result


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args:
        print("usage: python -m percopt_cli.perception.winograd.warm  (compiles the winograd backend's loops)",
              file=sys.stderr)
        return 2
    done = warm()
    if done.compiled:
        print(f"compiled the winograd backend's loops in {done.seconds:.1f} s; later runs load them from numba's cache")
    else:
        print(f"the winograd backend's loops are compiled already (loaded in {done.seconds:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

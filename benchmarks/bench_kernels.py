"""The renderer's compiled kernels against another tree's, on the same arguments in one process.

Usage: python benchmarks/bench_kernels.py --base ROOT [--rounds 9] [--calls 150] [--presets realistic,hard]

ROOT is another checkout (e.g. ``/work/base``, the commit before a change to the kernels;
the flat layout of before the subpackages is understood). This tree renders a block of
each preset and records the arguments of every kernel call (``kernels.draw_fused``, the
five ``fx_kernels`` effects, ``fx_kernels.photometric``); ROOT's
kernel modules are then loaded from their files beside this tree's, and each kernel of
both trees is called on the same arguments (images restored before every call),
alternately, ``--calls`` times per round: the minimum of each round, in microseconds per
image, and the median over ``--rounds`` rounds of the ratio this / ROOT are printed. The
minimum of many short calls is the figure least disturbed by other jobs; the load average
is printed (the machine is shared). The images of both trees are checked to be the same
bytes.

Both trees' kernels are compiled into a numba cache of this benchmark's own (a folder in
the system's temporary directory per pair of trees, kept between runs: the first run
compiles both), so the trees' caches are neither read nor written.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import inspect
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _cache_dir(argv: list[str]) -> Path:
    """This benchmark's numba cache for this tree against ``--base``: one folder per pair.

    numba keys a cached kernel by its file, not by the module name it was loaded under, so
    a tree measured once as ROOT and once as the base would find the other role's entries
    (whose environment names the other module) and fail to load them.
    """
    base = next((a.split("=", 1)[1] for a in argv if a.startswith("--base=")), None)
    if base is None and "--base" in argv[:-1]:
        base = argv[argv.index("--base") + 1]
    tag = hashlib.sha1(f"{ROOT}|{Path(base).resolve() if base else ''}".encode()).hexdigest()[:8]
    return Path(tempfile.gettempdir()) / f"percopt-bench-kernels-cache-{tag}"


os.environ.setdefault("NUMBA_CACHE_DIR", str(_cache_dir(sys.argv[1:])))
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from percopt_cli.core.config import ExperimentConfig  # noqa: E402
from percopt_cli.imaging import fx_kernels, kernels  # noqa: E402
from percopt_cli.imaging.render import Renderer  # noqa: E402

KERNELS = {  # module -> kernels called by the renderer (their arguments are recorded)
    "kernels": ("draw_fused",),
    "fx_kernels": ("red_objects", "marked_vehicle", "trees", "bridges", "photometric"),
}
MODULES = {"kernels": kernels, "fx_kernels": fx_kernels}


def record(preset: str, n: int) -> dict[str, tuple]:
    """The arguments of the first call of each kernel while this tree renders ``n`` images of ``preset``."""
    seen: dict[str, tuple] = {}
    saved = []
    for mod, names in KERNELS.items():
        m = MODULES[mod]
        for name in names:
            f = getattr(m, name)

            def spy(*args, _f=f, _key=f"{mod}.{name}"):
                if _key not in seen:
                    seen[_key] = tuple(a.copy() if isinstance(a, np.ndarray) else a for a in args)
                return _f(*args)

            saved.append((m, name, f))
            setattr(m, name, spy)
    try:
        cfg = ExperimentConfig()
        cfg.render.difficulty = preset
        r = Renderer.from_config(cfg)
        rng = np.random.default_rng(11)
        states = np.column_stack([rng.uniform(-0.85, 0.85, (n, 2)), rng.uniform(-np.pi, np.pi, n)])
        r.render(states, np.random.default_rng(12))
    finally:
        for m, name, f in saved:
            setattr(m, name, f)
    return seen


def load_other(root: Path) -> dict[str, object]:
    """ROOT's kernel modules, loaded from their files under names of their own."""
    tag = hashlib.sha1(str(root).encode()).hexdigest()[:8]
    out = {}
    for mod in KERNELS:
        path = root / "percopt_cli" / "imaging" / f"{mod}.py"
        if not path.is_file():
            path = root / "percopt_cli" / f"{mod}.py"  # the flat layout
        name = f"bench_other_{tag}_{mod}"
        spec = importlib.util.spec_from_file_location(name, path)
        m = importlib.util.module_from_spec(spec)
        sys.modules[name] = m
        spec.loader.exec_module(m)
        out[mod] = m
    return out


def caller(fn, args: tuple, key: str):
    """A call of ``fn`` on a copy of the recorded ``args`` (the image block restored first); the block's image count."""
    a = [x.copy() if isinstance(x, np.ndarray) else x for x in args]  # each tree its own arrays
    start = a[0].copy()
    params = list(inspect.signature(fn.py_func).parameters)
    if key == "fx_kernels.photometric" and "has_sh" in params:  # the earlier signature: flags, no order
        (images, _order, masks, sh_k, sh_id, sh_lo, gains, wl, wh, bank, no, z8, so, a2, b, lut, tab) = a
        old = [images, masks is not None, masks if masks is not None else np.zeros((1, 1), np.uint8), sh_k, sh_id,
               sh_lo, gains is not None, gains if gains is not None else np.zeros((1, 3), np.float32), wl, wh,
               bank is not None, bank if bank is not None else np.zeros(1, np.uint8), no, z8 is not None,
               z8 if z8 is not None else np.zeros(1, np.int8), so, a2, b, lut, tab]

        def call():
            images[...] = start
            fn(*old)
        return call, images.shape[0], images
    if key == "fx_kernels.photometric":  # the order is computed by the caller (effects.photometric): timed too
        so = a[12]

        def call():
            a[0][...] = start
            a[1] = np.argsort(so) if a[11] is not None else np.arange(start.shape[0])
            fn(*a)
        return call, start.shape[0], a[0]

    def call():
        a[0][...] = start
        fn(*a)
    return call, start.shape[0], a[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--base", type=Path, required=True, help="the other tree (e.g. /work/base)")
    ap.add_argument("--rounds", type=int, default=9, help="rounds; the median ratio is printed")
    ap.add_argument("--calls", type=int, default=150, help="calls of each kernel per round (the minimum is kept)")
    ap.add_argument("--presets", default="realistic,hard")
    ap.add_argument("--n", type=int, default=682, help="images rendered per preset (one block: 682)")
    args = ap.parse_args()
    print(f"load average at the start: {os.getloadavg()[0]:.2f}; numba cache {os.environ['NUMBA_CACHE_DIR']}")
    other = load_other(args.base.resolve())
    print(f"  {'kernel':28s} {'base us/img':>12s} {'this us/img':>12s} {'this/base':>10s}  (rounds)")
    for preset in args.presets.split(","):
        print(f"[{preset}]")
        for key, rec in record(preset, args.n).items():
            mod, name = key.split(".")
            a_call, per, a_out = caller(getattr(other[mod], name), rec, key)
            b_call, _, b_out = caller(getattr(MODULES[mod], name), rec, key)
            a_call(), b_call()  # compile or load, and the bytes
            if not np.array_equal(a_out, b_out):
                raise SystemExit(f"{key}: the two trees' kernels drew different bytes")
            ratios, ta, tb = [], [], []
            for _ in range(args.rounds):
                best = [float("inf"), float("inf")]
                for _ in range(args.calls):
                    for i, c in enumerate((a_call, b_call)):
                        t0 = time.perf_counter()
                        c()
                        best[i] = min(best[i], time.perf_counter() - t0)
                ta.append(best[0] / per * 1e6)
                tb.append(best[1] / per * 1e6)
                ratios.append(best[1] / best[0])
            print(f"  {key:28s} {statistics.median(ta):12.3f} {statistics.median(tb):12.3f} "
                  f"{statistics.median(ratios):10.3f}  ({min(ratios):.3f}-{max(ratios):.3f}); "
                  f"load {os.getloadavg()[0]:.1f}", flush=True)
    print(f"load average at the end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()

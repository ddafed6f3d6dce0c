"""Per-effect rendering cost of the realistic / hard effects: the numpy code against the numba kernels.

For each preset, ``--n`` images (default 4,000) are drawn in blocks of ``--block`` (682, the
renderer's block of 64 x 64 images) through the whole pipeline, timing every effect's
``apply``. The old pipeline (effects.py's effects replaced by their numpy implementation
before the kernels, tests/fx_reference.py) and the new one alternate ``--runs`` times in
this process; each figure is the minimum over the runs, in microseconds per image. The
two pipelines' images are checked to be the same bytes. Then each effect is timed alone
on one block replayed from the state the pipeline gave it (``--calls`` calls each, old
and new, the minimum): on a loaded machine this is the less preempted figure, the
pipeline's the throughput actually seen. The load average is printed at the start and
the end (the development machine is shared).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_effects.py [--n 4000] [--block 682] [--runs 3] \
        [--calls 15] [--tilt]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import fx_reference as ref  # noqa: E402  (tests/: the numpy implementation)

from percopt_cli.core.config import load_config  # noqa: E402
from percopt_cli.imaging.render import Frame, Renderer  # noqa: E402


def run_pipeline(r: Renderer, old: bool, n: int, block: int, seed: int = 0) -> tuple[dict[str, float], np.ndarray]:
    """Draw ``n`` images; returns the seconds per effect (summed over blocks) and the images."""
    rng = np.random.default_rng(seed)
    st = np.column_stack([rng.uniform(-0.85, 0.85, (n, 2)), rng.uniform(-math.pi, math.pi, n)])
    out = np.empty((n,) + r.image_shape, np.uint8)
    pixels, theta = r.camera.world_to_pixel(st[:, :2]), st[:, 2]
    spent = {e.name: 0.0 for e in r.effects}
    g = np.random.default_rng(seed + 1)
    for s in range(0, n, block):
        e = min(n, s + block)
        u = g.random((e - s, r.n_draws))
        draws = r.split_draws(u)
        frame = Frame(images=out[s:e], pixels=pixels[s:e], theta=theta[s:e], draws=draws)
        for eff in r.effects:
            t0 = time.perf_counter()
            if old and eff.name in ref.APPLY:
                ref.APPLY[eff.name](eff, frame)
            else:
                eff.apply(frame)
            spent[eff.name] += time.perf_counter() - t0
    return spent, out


def time_alone(r: Renderer, block: int, calls: int) -> dict[bool, dict[str, float]]:
    """us per image of each effect applied alone to one block, replayed from its pipeline input."""
    rng = np.random.default_rng(7)
    st = np.column_stack([rng.uniform(-0.85, 0.85, (block, 2)), rng.uniform(-math.pi, math.pi, block)])
    u = rng.random((block, r.n_draws))
    draws = r.split_draws(u)
    images = np.empty((block,) + r.image_shape, np.uint8)
    frame = Frame(images=images, pixels=r.camera.world_to_pixel(st[:, :2]), theta=st[:, 2], draws=draws)
    before = {}
    for eff in r.effects:
        before[eff.name] = images.copy()
        eff.apply(frame)
    out: dict[bool, dict[str, float]] = {True: {}, False: {}}
    for eff in r.effects:
        if eff.name not in ref.APPLY:
            continue
        for old in (True, False):
            best = math.inf
            for _ in range(calls):
                images[...] = before[eff.name]
                t0 = time.perf_counter()
                ref.APPLY[eff.name](eff, frame) if old else eff.apply(frame)
                best = min(best, time.perf_counter() - t0)
            out[old][eff.name] = best / block * 1e6
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=4000, help="images per run")
    ap.add_argument("--block", type=int, default=682, help="images per block (the renderer's: 682)")
    ap.add_argument("--runs", type=int, default=3, help="runs of each pipeline (the minimum is reported)")
    ap.add_argument("--calls", type=int, default=15, help="calls of each effect alone on one block")
    ap.add_argument("--tilt", action="store_true", help="switch the tilted camera on as well")
    args = ap.parse_args()
    from conftest import CONFIG

    print(f"load average at the start: {os.getloadavg()[0]:.2f}")
    for preset in ("realistic", "hard"):
        cfg = load_config(CONFIG)
        cfg.render.difficulty = preset
        cfg.render.effects = {"tilt": True} if args.tilt else {}
        r = Renderer.from_config(cfg)
        for old in (False, True):  # compile the kernels, warm the caches
            run_pipeline(r, old, min(args.n, 2 * args.block), args.block)
        best: dict[bool, dict[str, float]] = {}
        for _ in range(args.runs):
            images = {}
            for old in (True, False):
                spent, images[old] = run_pipeline(r, old, args.n, args.block)
                best[old] = {k: min(v, best.get(old, {}).get(k, math.inf)) for k, v in spent.items()}
            if not np.array_equal(images[True], images[False]):
                raise SystemExit(f"[{preset}] the numpy and the kernel pipelines drew different images")
        us = {old: {k: v / args.n * 1e6 for k, v in b.items()} for old, b in best.items()}
        mine = [k for k in us[True] if k in ref.APPLY]
        print(f"\n[{preset}] us per image, numpy -> kernels (min of {args.runs} runs of {args.n:,} images, "
              f"blocks of {args.block}; the same bytes)")
        for k in mine:
            print(f"  {k:15s} {us[True][k]:7.1f} -> {us[False][k]:6.2f}")
        tot_old, tot_new = sum(us[True][k] for k in mine), sum(us[False][k] for k in mine)
        print(f"  {'total':15s} {tot_old:7.1f} -> {tot_new:6.2f}  ({tot_old / tot_new:.1f}x)")
        print("  the other stages (render.py, jpeg), us per image:",
              ", ".join(f"{k} {us[False][k]:.1f}" for k in us[False] if k not in mine))
        alone = time_alone(r, args.block, args.calls)
        print(f"  each effect alone on one block of {args.block} (min of {args.calls} calls), numpy -> kernels:")
        for k in mine:
            print(f"  {k:15s} {alone[True][k]:7.1f} -> {alone[False][k]:6.2f}")
        print(f"  {'total':15s} {sum(alone[True][k] for k in mine):7.1f} -> {sum(alone[False][k] for k in mine):6.2f}")
    print(f"\nload average at the end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()

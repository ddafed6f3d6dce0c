"""Speed of `percopt gen-data` against a naive per-image cv2 renderer and a plain memory copy.

Usage: python benchmarks/bench_gen_data.py [N] [WORKERS] [NAIVE_N] [REPEATS] [DIR ...] [--difficulty=NAME]
  N        images written by percopt (default 94,500, the paper's dataset)
  WORKERS  worker processes (default 2)
  NAIVE_N  images drawn by the naive baseline; its rate is extrapolated to N (default 3,000)
  REPEATS  repetitions of every timing, interleaved; medians are reported (default 3)
  DIR      where to write (default: a temporary folder inside the repository; give several,
           e.g. `. /tmp`, to compare file systems); also timed there: writing the same number
           of bytes with plain f.write (the file-system limit). Every timed write starts
           after os.sync(), so no run pays for the dirty pages of the one before.

Config: configs/paper.yaml (render.difficulty: paper, the default randomization of the
paper preset: brightness, contrast, noise, 2 distractors); ``--difficulty=realistic`` (or
``hard``) anywhere on the line renders that preset instead (the naive loop stays the
paper one: the perception benchmark's baseline). Prints images/s for each, the
ratios, the numpy copy rate of the same bytes (the memory-bandwidth limit) and the load
average around every measurement (the machine is shared: read the ratios, not the rates).
"""

from __future__ import annotations

import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from percopt_cli.core.config import load_config  # noqa: E402
from percopt_cli.imaging.render import Renderer  # noqa: E402
from percopt_cli.io.dataset import write_dataset  # noqa: E402
from percopt_cli.world.sampling import sample_states, sampling_box  # noqa: E402


def naive_images(cfg, states: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A Python loop that draws each image from scratch with cv2 (background, vehicle, noise)."""
    import cv2

    cam = cfg.camera
    size, s = cam.size, 16  # cv2 sub-pixel shift: 4 bits
    mpp = cam.extent / size
    a_min, b_max = cam.center[0] - cam.extent / 2, cam.center[1] + cam.extent / 2

    def px(a, b):
        return (int(round(((a - a_min) / mpp - 0.5) * s)), int(round(((b_max - b) / mpp - 0.5) * s)))

    out = np.empty((len(states), size, size, 3), np.uint8)
    ring = cfg.scene.roundabout
    for i, (a, b, th) in enumerate(states):
        img = np.empty((size, size, 3), np.uint8)
        img[:] = (78, 122, 58)
        for road in cfg.scene.roads:
            for p, q in zip(road.points[:-1], road.points[1:], strict=True):
                cv2.line(img, px(*p), px(*q), (88, 94, 106), max(1, int(road.width / mpp)), cv2.LINE_AA, 4)
        c = px(*ring.center)
        cv2.circle(img, c, int(ring.outer_radius / mpp * s), (88, 94, 106), -1, cv2.LINE_AA, 4)
        cv2.circle(img, c, int(ring.island_radius / mpp * s), (70, 124, 40), -1, cv2.LINE_AA, 4)
        mid = int(0.5 * (ring.island_radius + ring.outer_radius) / mpp * s)
        for k in range(0, 360, 20):
            cv2.ellipse(img, c, (mid, mid), 0, k, k + 10, (214, 226, 226), 1, cv2.LINE_AA, 4)
        h = cfg.render.vehicle_size / 2
        corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
        rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        w = corners @ rot.T + [a, b]
        cv2.fillPoly(img, [np.array([px(*p) for p in w], np.int32)], cfg.render.vehicle_color, cv2.LINE_AA, 4)
        gain = 1 + rng.uniform(-0.08, 0.08)
        off = rng.uniform(-20, 20)
        noisy = (img.astype(np.float32) - 128) * gain + 128 + off + rng.normal(0, 3.0, img.shape)
        out[i] = np.clip(noisy, 0, 255).astype(np.uint8)
    return out


def _load() -> str:
    a, b, c = os.getloadavg()
    return f"load {a:.2f} {b:.2f} {c:.2f}"


def main() -> None:
    args = [a for a in sys.argv[1:] if not a.startswith("--difficulty=")]
    difficulty = next((a.split("=", 1)[1] for a in sys.argv[1:] if a.startswith("--difficulty=")), "paper")
    n = int(args[0]) if len(args) > 0 else 94_500
    workers = int(args[1]) if len(args) > 1 else 2
    naive_n = int(args[2]) if len(args) > 2 else 3_000
    repeats = int(args[3]) if len(args) > 3 else 3
    dirs = [Path(d) for d in args[4:]] or [ROOT]
    cfg = load_config(ROOT / "configs" / "paper.yaml", [f"render.difficulty={difficulty}"])
    print(f"{_load()} before; cores: {os.cpu_count()}; config configs/paper.yaml (difficulty: {difficulty}, "
          f"randomize {cfg.render.randomize.model_dump()})")
    nbytes = n * cfg.camera.size * cfg.camera.size * 3
    r = Renderer.from_config(cfg)
    box = sampling_box(r.scene, r.camera, r.vehicle_margin())

    # Naive baseline (one process), extrapolated to n.
    k = min(n, naive_n)
    st = sample_states(r.scene, box, cfg.dataset.r_tr, k, np.random.default_rng(0))
    t_naive = []
    for _ in range(repeats):
        t = time.perf_counter()
        naive_images(cfg, st, np.random.default_rng(1))
        t_naive.append((time.perf_counter() - t) * n / k)
    naive = float(np.median(t_naive))
    print(f"naive cv2 loop: {n / naive:,.0f} images/s -> {n:,} images in {naive:.1f} s "
          f"(median of {repeats}, extrapolated from {k:,}, in memory, one process; {_load()})")

    # End to end, per directory: plain write and percopt interleaved.
    for where in dirs:
        tmp = Path(tempfile.mkdtemp(prefix=".bench-gen-data-", dir=where))
        try:
            block = np.ones(1 << 26, np.uint8)
            t_w, t_pc = [], []
            for _ in range(repeats):
                os.sync()  # every run starts with no dirty pages left by the one before
                t = time.perf_counter()
                with open(tmp / "plain.bin", "wb") as f:
                    for _ in range(nbytes // block.size):
                        f.write(block.data)
                    f.write(block[: nbytes % block.size].data)
                t_w.append(time.perf_counter() - t)
                (tmp / "plain.bin").unlink()
                os.sync()
                t = time.perf_counter()
                m = write_dataset(cfg, tmp / "data", n=n, workers=workers)
                t_pc.append(time.perf_counter() - t)
                shutil.rmtree(tmp / "data")
            w, pc = float(np.median(t_w)), float(np.median(t_pc))
            print(f"[{where.resolve()}] plain f.write of {nbytes / 1e9:.2f} GB: {w:.2f} s = {nbytes / 1e9 / w:.2f} GB/s "
                  f"(runs {', '.join(f'{x:.2f}' for x in t_w)} s)")
            print(f"[{where.resolve()}] percopt gen-data: {n:,} images on disk in {pc:.2f} s = {n / pc:,.0f} images/s "
                  f"(runs {', '.join(f'{x:.2f}' for x in t_pc)} s; workers={workers}, {len(m.shards)} shards, "
                  f"SHA-256 included; target <= 3 s)")
            print(f"[{where.resolve()}] ratio end to end vs naive: {naive / pc:.1f}x (target >= 10x); "
                  f"percopt / plain write: {w / pc:.0%}; {_load()}")
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    # In-memory rendering (one process) against a plain copy of the same bytes, interleaved.
    m_n = min(n, 20_000)
    st = sample_states(r.scene, box, cfg.dataset.r_tr, m_n, np.random.default_rng(2))
    out = np.ones((m_n,) + r.image_shape, np.uint8)
    src = np.full_like(out, 7)
    t = time.perf_counter()
    r.render(st[:8], np.random.default_rng(3))  # numba import + compiled-kernel load, once per process
    print(f"kernel load before timing (numba import, cached kernels; ~0 when the gen-data runs above loaded them): "
          f"{time.perf_counter() - t:.2f} s (not counted below)")
    t_r, t_c = [], []
    for _ in range(max(5, repeats)):
        t = time.perf_counter()
        r.render(st, np.random.default_rng(3), out=out)
        t_r.append(time.perf_counter() - t)
        t = time.perf_counter()
        np.copyto(out, src)
        t_c.append(time.perf_counter() - t)
    ratios = [c / x for c, x in zip(t_c, t_r, strict=True)]
    tr, tc = float(np.median(t_r)), float(np.median(t_c))
    gb = out.nbytes / 1e9
    print(f"in-memory render (1 process): {m_n / tr:,.0f} images/s = {gb / tr:.2f} GB/s (median of {len(t_r)})")
    print(f"numpy copy of the same bytes: {m_n / tc:,.0f} images/s = {gb / tc:.2f} GB/s")
    print(f"render / copy: median {np.median(ratios):.0%} (runs {', '.join(f'{x:.0%}' for x in ratios)}; "
          f"target >= 40%; {_load()})")


if __name__ == "__main__":
    main()

"""Speed of `percopt gen-data` against a naive per-image cv2 renderer and a plain memory copy.

Usage: python benchmarks/bench_gen_data.py [N] [WORKERS] [NAIVE_N] [DIR]
  N        images written by percopt (default 94,500, the paper's dataset)
  WORKERS  worker processes (default 2)
  NAIVE_N  images drawn by the naive baseline; its rate is extrapolated to N (default 3,000)
  DIR      where to write (default: the system temp dir); also timed: writing the same
           number of bytes there with plain f.write (the file-system limit)

Prints images/s for each, the ratios, the numpy copy rate of the same bytes (the memory
bandwidth limit) and the load average seen. Default randomization (paper preset) throughout.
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

from percopt_cli.config import load_config  # noqa: E402
from percopt_cli.dataset import sample_states, sampling_box, write_dataset  # noqa: E402
from percopt_cli.render import Renderer  # noqa: E402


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


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 94_500
    workers = int(sys.argv[2]) if len(sys.argv) > 2 else 2
    naive_n = int(sys.argv[3]) if len(sys.argv) > 3 else 3_000
    cfg = load_config(ROOT / "configs" / "roundabout.yaml")
    print(f"load average before: {os.getloadavg()}  cores: {os.cpu_count()}")
    where = sys.argv[4] if len(sys.argv) > 4 else None
    tmp = Path(tempfile.mkdtemp(prefix="bench-gen-data-", dir=where))
    try:
        nbytes = n * cfg.camera.size * cfg.camera.size * 3
        block = np.ones(1 << 26, np.uint8)
        t = time.perf_counter()
        with open(tmp / "plain.bin", "wb") as f:
            for _ in range(nbytes // block.size):
                f.write(block.data)
            f.write(block[: nbytes % block.size].data)
        t_w = time.perf_counter() - t
        (tmp / "plain.bin").unlink()
        print(f"plain f.write of {nbytes / 1e9:.2f} GB into {tmp.parent}: {t_w:.2f} s = {nbytes / 1e9 / t_w:.2f} GB/s")
        t = time.perf_counter()
        m = write_dataset(cfg, tmp / "data", n=n, workers=workers)
        t_pc = time.perf_counter() - t
        print(f"percopt gen-data: {n:,} images ({nbytes / 1e9:.2f} GB) on disk in {t_pc:.2f} s "
              f"= {n / t_pc:,.0f} images/s  (workers={workers}, {len(m.shards)} shards, SHA-256 included)")
        shutil.rmtree(tmp / "data")

        r = Renderer.from_config(cfg)
        box = sampling_box(r.scene, r.camera, r.vehicle_margin())
        k = min(n, naive_n)
        st = sample_states(r.scene, box, cfg.dataset.r_tr, k, np.random.default_rng(0))
        t = time.perf_counter()
        imgs = naive_images(cfg, st, np.random.default_rng(1))
        np.save(tmp / "naive.npy", imgs)
        t_naive = (time.perf_counter() - t) * n / k
        print(f"naive cv2 loop:  {k / (t_naive * k / n):,.0f} images/s, {n:,} images in {t_naive:.1f} s "
              f"(extrapolated from {k:,}, one process)")
        print(f"ratio end to end: {t_naive / t_pc:.1f}x  (target >= 10x; percopt with {workers} workers)")

        # In-memory rendering (one process) against a plain copy of the same bytes.
        m_n = min(n, 20_000)
        st = sample_states(r.scene, box, cfg.dataset.r_tr, m_n, np.random.default_rng(2))
        out = np.ones((m_n,) + r.image_shape, np.uint8)
        src = np.full_like(out, 7)
        best_r = best_c = math.inf
        for _ in range(3):
            t = time.perf_counter()
            r.render(st, np.random.default_rng(3), out=out)
            best_r = min(best_r, time.perf_counter() - t)
            t = time.perf_counter()
            np.copyto(out, src)
            best_c = min(best_c, time.perf_counter() - t)
        gb = out.nbytes / 1e9
        print(f"in-memory render (1 process): {m_n / best_r:,.0f} images/s = {gb / best_r:.2f} GB/s")
        print(f"numpy copy of the same bytes: {m_n / best_c:,.0f} images/s = {gb / best_c:.2f} GB/s")
        print(f"render / copy: {best_c / best_r:.0%}  (target >= 40%)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()

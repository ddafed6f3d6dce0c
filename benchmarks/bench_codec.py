"""The jpeg effect's kernel against libjpeg: codec.jpeg_roundtrip vs effects.jpeg (the mosaic cv2 path).

Usage: python benchmarks/bench_codec.py [--n 2046] [--block 682] [--quality 70] [--reps 7]
           [--config configs/roundabout.yaml] [--preset realistic]

Renders N images of the preset with its jpeg effect switched off (the images the effect
receives in the renderer), then, in one process and on the same blocks of BLOCK images:

* ``effects.jpeg`` -- libjpeg-turbo through OpenCV, one encode/decode of a tall mosaic per
  block (the renderer's jpeg path before this kernel);
* ``codec.jpeg_roundtrip`` -- the numba kernel.

Each is timed over all blocks REPS times, alternating; the best and the median pass are
printed in microseconds per image, with their ratio. The kernel's compile (or cache load)
is done and timed first, apart. Fidelity on the same images: bytes equal to OpenCV's
per-image encode/decode (the kernel's reference; the mosaic differs from it only in the
first and last rows, where its chroma upsampling sees the grey gap), and PSNR between the
kernel and the mosaic. The load average is printed before and after (the machine is shared).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from percopt_cli.core.config import load_config  # noqa: E402
from percopt_cli.imaging import effects  # noqa: E402
from percopt_cli.imaging.render import Renderer  # noqa: E402


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


def per_image_libjpeg(images: np.ndarray, quality: int) -> np.ndarray:
    import cv2

    out = np.empty_like(images)
    for i, img in enumerate(images):
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
        out[i] = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2046, help="images (default 3 blocks of 682)")
    ap.add_argument("--block", type=int, default=682, help="images per call (the renderer's block)")
    ap.add_argument("--quality", type=int, default=70, help="IJG quality (realistic preset: 70, hard: 40)")
    ap.add_argument("--reps", type=int, default=7, help="timed passes over all blocks, each method")
    ap.add_argument("--config", default=str(ROOT / "configs" / "roundabout.yaml"))
    ap.add_argument("--preset", default="realistic", help="render.difficulty of the images")
    args = ap.parse_args()

    print(f"load average at start: {os.getloadavg()}")
    cfg = load_config(args.config, [f"render.difficulty={args.preset}", "render.effects.jpeg=false"])
    renderer = Renderer.from_config(cfg)
    rng = np.random.default_rng(12345)
    box = np.array([0.85, 0.85])
    states = np.column_stack([rng.uniform(-box, box, (args.n, 2)), rng.uniform(-np.pi, np.pi, args.n)])
    images = renderer.render(states, np.random.default_rng(1))
    print(f"{args.n} images {images.shape[1]}x{images.shape[2]} ({args.preset}, jpeg off), "
          f"blocks of {args.block}, quality {args.quality}")

    t0 = time.perf_counter()
    from percopt_cli.imaging import codec

    codec.jpeg_roundtrip(images[:2], args.quality)
    print(f"codec import + compile/cache load: {time.perf_counter() - t0:.2f} s (not counted below)")
    effects.jpeg(images[:2], args.quality)  # cv2 import, first call

    blocks = [slice(s, min(args.n, s + args.block)) for s in range(0, args.n, args.block)]
    out = np.empty_like(images)
    mosaic = np.empty_like(images)
    t_mosaic, t_codec = [], []
    for _ in range(args.reps):
        t = time.perf_counter()
        for b in blocks:
            mosaic[b] = effects.jpeg(images[b], args.quality)
        t_mosaic.append(time.perf_counter() - t)
        t = time.perf_counter()
        for b in blocks:
            codec.jpeg_roundtrip(images[b], args.quality, out=out[b])
        t_codec.append(time.perf_counter() - t)
    us = 1e6 / args.n
    bm, bc = min(t_mosaic) * us, min(t_codec) * us
    mm, mc = statistics.median(t_mosaic) * us, statistics.median(t_codec) * us
    print(f"effects.jpeg (cv2 mosaic):  best {bm:7.2f} us/image  median {mm:7.2f}")
    print(f"codec.jpeg_roundtrip:       best {bc:7.2f} us/image  median {mc:7.2f}")
    print(f"ratio (mosaic / codec):     best {bm / bc:5.2f}x  median {mm / mc:5.2f}x")

    ref = per_image_libjpeg(images, args.quality)
    equal = np.all(out == ref, axis=(1, 2, 3))
    print(f"codec vs per-image cv2 encode/decode: {int(equal.sum())}/{args.n} images byte-identical, "
          f"max |diff| {int(np.abs(out.astype(int) - ref).max())}")
    inner = (slice(None), slice(1, -1))
    print(f"codec vs mosaic: PSNR {psnr(out, mosaic):.1f} dB (rows 1..H-2: {psnr(out[inner], mosaic[inner]):.1f} dB), "
          f"max |diff| {int(np.abs(out.astype(int) - mosaic).max())}; "
          f"both vs the input: {psnr(out, images):.2f} / {psnr(mosaic, images):.2f} dB")
    print(f"load average at end: {os.getloadavg()}")


if __name__ == "__main__":
    main()

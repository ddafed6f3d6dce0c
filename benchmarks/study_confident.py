"""Study: the confident mistakes, the images a model gets wrong by more than 2 px and still accepts.

Usage: python benchmarks/study_confident.py MODEL_DIR --out FIGURE.png [--seed 1] [--n 20000]
           [--threshold 0.65] [--over 2] [--threads 2] [--config configs/roundabout.yaml]

Renders ``--n`` fresh images of stream seed ``--seed`` (``percopt evaluate --fresh N --seed S``'s),
finds those with a confidence of at least ``--threshold`` and an error over ``--over`` px, and
draws each as a 24 px crop around the true position (green +; the estimate: magenta x) twice:
as rendered, and drawn again from the same draws without the JPEG step (the last effect, so
nothing else changes). Without JPEG the vehicle and its white roof square are plain to see;
the figure shows what the compression leaves of them (docs/perception.md). Not a test.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from study_threshold import common_args, fresh_results  # noqa: E402

HALF = 12
"""Half the crop's side, px."""
SCALE = 10
"""Magnification of the crops."""


def _images(cfg, n: int, seed: int, want: list[int]) -> dict[int, np.ndarray]:
    from percopt_cli.perception.sources import KEY_EVAL, Sampler, stream

    out, i0 = {}, 0
    for b in stream(Sampler(cfg), n, seed, KEY_EVAL):
        for w in want:
            if i0 <= w < i0 + len(b.images):
                out[w] = b.images[w - i0]
        i0 += len(b.images)
    return out


def _tile(image: np.ndarray, true: np.ndarray, est: np.ndarray, label: str) -> np.ndarray:
    import cv2

    c = np.clip(np.round(true).astype(int), HALF, image.shape[0] - HALF)
    crop = image[c[1] - HALF:c[1] + HALF, c[0] - HALF:c[0] + HALF]
    big = cv2.resize(crop, (2 * HALF * SCALE,) * 2, interpolation=cv2.INTER_NEAREST).copy()

    def at(p):
        return tuple(int(v) for v in (p - (c - HALF)) * SCALE + SCALE / 2)

    cv2.drawMarker(big, at(true), (0, 255, 0), cv2.MARKER_CROSS, 18, 1)
    cv2.drawMarker(big, at(est), (255, 0, 255), cv2.MARKER_TILTED_CROSS, 18, 1)
    cv2.putText(big, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1)
    return np.pad(big, ((2, 2), (2, 2), (0, 0)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--threshold", type=float, default=0.65)
    ap.add_argument("--over", type=float, default=2.0)
    common_args(ap)
    args = ap.parse_args(argv)

    import cv2
    import torch

    from percopt_cli.core.config import load_config

    torch.set_num_threads(args.threads)
    res = fresh_results(args.model, load_config(args.config, []), args.n, args.seed)
    bad = np.nonzero((res.confidence >= args.threshold) & (res.errors_px > args.over))[0]
    bad = bad[np.argsort(-res.errors_px[bad])]
    if not bad.size:
        print(f"no accepted image over {args.over:g} px at {args.threshold:g}: nothing drawn")
        return 0
    want = [int(i) for i in bad]
    rows = []
    for extra, name in (([], "as rendered"), (["render.effects.jpeg=false"], "no JPEG")):
        imgs = _images(load_config(args.config, extra), args.n, args.seed, want)
        rows.append(np.concatenate([
            _tile(imgs[i], res.true_px[i], res.est_px[i],
                  f"{i}: {res.errors_px[i]:.2f} px, c {res.confidence[i]:.3f}" if not extra else name)
            for i in want], 1))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(np.concatenate(rows, 0), cv2.COLOR_RGB2BGR))
    for i in want:
        print(f"image {i}: error {res.errors_px[i]:.2f} px, confidence {res.confidence[i]:.3f}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

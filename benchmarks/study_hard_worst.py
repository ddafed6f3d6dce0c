"""Study: can the vehicle be seen on a model's worst images, with and without JPEG?

Usage: python benchmarks/study_hard_worst.py MODEL_DIR [--n 5000] [--worst 9] [--difficulty hard]
           [--out hard-worst-jpeg.png]

Evaluates MODEL_DIR on ``--n`` fresh images of ``--difficulty`` (the stream ``percopt
evaluate --fresh N`` uses), takes its ``--worst`` images and draws each again with the same
states and the same random draws, only the JPEG effect changed: the preset's quality, 55, 70
and none (JPEG draws nothing from the random stream, so everything else is identical; the
script checks the states). One row per variant, a 24 x 24 px crop around the true position
(circled), enlarged 5x. (docs/perception-difficulty.md showed it before the visibility fix; its successor there is
benchmarks/study_visibility.py.) Not a test.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from percopt_cli.core.config import load_config  # noqa: E402


def _images_at(cfg, n: int, indices: list[int]) -> tuple[np.ndarray, np.ndarray]:
    from percopt_cli.perception.sources import KEY_EVAL, Sampler, stream

    want = sorted(indices)
    imgs, states, i0 = [], [], 0
    for b in stream(Sampler(cfg), n, 0, KEY_EVAL):
        for w in want:
            if i0 <= w < i0 + len(b.states):
                imgs.append(b.images[w - i0])
                states.append(b.states[w - i0])
        i0 += len(b.states)
    return np.array(imgs), np.array(states)


def _crop(im: np.ndarray, u: float, v: float, half: int = 12, scale: int = 5) -> np.ndarray:
    import cv2

    pad = np.pad(im, ((half, half), (half, half), (0, 0)), mode="edge")
    cx, cy = int(round(u)) + half, int(round(v)) + half
    crop = cv2.resize(pad[cy - half:cy + half, cx - half:cx + half], (2 * half * scale,) * 2,
                      interpolation=cv2.INTER_NEAREST)
    cv2.circle(crop, (half * scale, half * scale), 14, (0, 255, 255), 1)
    return np.pad(crop, ((2, 2), (2, 2), (0, 0)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("--n", type=int, default=5000)
    ap.add_argument("--worst", type=int, default=9)
    ap.add_argument("--difficulty", default="hard")
    ap.add_argument("--out", type=Path, default=Path("hard-worst-jpeg.png"))
    args = ap.parse_args(argv)

    import cv2

    from percopt_cli.perception.estimators import NetworkEstimator
    from percopt_cli.perception.evaluate import evaluate_set
    from percopt_cli.perception.sources import KEY_EVAL, Sampler, stream

    base = ["render.difficulty=" + args.difficulty]
    cfg = load_config(None, base)
    est = NetworkEstimator.load(args.model, cfg)
    res = evaluate_set(est, stream(Sampler(cfg), args.n, 0, KEY_EVAL), "fresh")
    worst = [int(i) for i in np.argsort(res.errors_px)[::-1][:args.worst]]
    print(f"{args.n:,} fresh {args.difficulty} images: worst errors "
          + ", ".join(f"{res.errors_px[i]:.1f}" for i in worst) + " px")
    variants = [("the preset", []), ("quality 55", ["render.effects.jpeg.quality=55"]),
                ("quality 70", ["render.effects.jpeg.quality=70"]), ("no JPEG", ["render.effects.jpeg=false"])]
    rows, ref = [], None
    for name, ov in variants:
        imgs, states = _images_at(load_config(None, base + ov), args.n, worst)
        if ref is None:
            ref = states
        elif not np.array_equal(states, ref):
            raise SystemExit(f"{name}: the states differ; the comparison would not be of the same images")
        px = est._camera.world_to_pixel(states[:, :2])
        rows.append(np.concatenate([_crop(im, *px[j]) for j, im in enumerate(imgs)], 1))
        print(f"  row {len(rows)}: {name}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(np.concatenate(rows, 0), cv2.COLOR_RGB2BGR),
                [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

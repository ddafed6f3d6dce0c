"""Study: can the vehicle be seen? The vehicle signal and the red it keeps, per preset.

Usage: python benchmarks/study_visibility.py [--n 3000] [--out docs/img/hard-visibility.png]

For each variant, on ``--n`` images of the default scene's roads (the same states and
draws for every variant: neither the marking size nor the JPEG quality draws anything):

- the *vehicle signal* (:func:`percopt_cli.imaging.visibility.vehicle_signal`): the norm of
  what the vehicle changes near its centre, against its twin drawn without it; the share
  under 100, 150 and 200 grey levels;
- the *red left*: the largest Cr difference (ITU-R BT.601, as JPEG) between the image and its
  twin over the vehicle's own pixels (within ``vehicle_reach`` of the true position), and the
  share under 10 (the red is gone: the vehicle is a pale blob like the white and grey
  distractor discs).

The figure: the ten images of the lowest signal under the ``hard`` preset before issue 13's
fix (marking 0.5, JPEG quality 40), a 20 x 20 px crop around the true position (circled), enlarged;
below, the same draws with the preset as it is, then without JPEG. docs/perception-difficulty.md
shows it. Not a test.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from percopt_cli.core.config import load_config  # noqa: E402

OLD_HARD = ["render.difficulty=hard", "render.effects.marking.size=0.5", "render.effects.jpeg.quality=40"]
VARIANTS = [
    ("realistic", []),
    ("hard before the fix (marking 0.5, JPEG 40)", OLD_HARD),
    ("  only the marking 0.7", OLD_HARD + ["render.effects.marking.size=0.7"]),
    ("  only JPEG 55", OLD_HARD + ["render.effects.jpeg.quality=55"]),
    ("  only JPEG 70", OLD_HARD + ["render.effects.jpeg.quality=70"]),
    ("  marking 0.7, JPEG 55", OLD_HARD + ["render.effects.marking.size=0.7", "render.effects.jpeg.quality=55"]),
    ("hard (marking 0.7, JPEG 70)", ["render.difficulty=hard"]),
    ("hard without JPEG", ["render.difficulty=hard", "render.effects.jpeg=false"]),
]
BEFORE, NOW, NO_JPEG = VARIANTS[1][0], VARIANTS[-2][0], VARIANTS[-1][0]


def _cr(x: np.ndarray) -> np.ndarray:
    x = x.astype(np.float64)
    return 0.5 * x[..., 0] - 0.418688 * x[..., 1] - 0.081312 * x[..., 2]


def measure(overrides: list[str], n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, object]:
    """Signal, red left, images and states of ``n`` images of the variant (states seed 11, draws 12)."""
    from percopt_cli.imaging.visibility import vehicle_signal
    from percopt_cli.perception.sources import Sampler

    s = Sampler(load_config(None, overrides))
    r = s.renderer
    states = s.states(n, np.random.default_rng(11)).astype(np.float64)
    signal, images, twin = vehicle_signal(r, states, 12)
    px = r.camera.world_to_pixel(states[:, :2])
    g = np.arange(r.camera.size, dtype=np.float64)
    near = (g[None, None, :] - px[:, 0, None, None]) ** 2 + (g[None, :, None] - px[:, 1, None, None]) ** 2 \
        <= r.vehicle_reach ** 2
    red = np.where(near, _cr(images) - _cr(twin), -np.inf).max(axis=(1, 2))
    return signal, red, images, px, r


def _crops(images: np.ndarray, px: np.ndarray, idx: list[int], half: int = 10, scale: int = 8) -> np.ndarray:
    import cv2

    out = []
    for j in idx:
        pad = np.pad(images[j], ((half, half), (half, half), (0, 0)), mode="edge")
        cx, cy = int(round(px[j, 0])) + half, int(round(px[j, 1])) + half
        c = cv2.resize(pad[cy - half:cy + half, cx - half:cx + half], (2 * half * scale,) * 2,
                       interpolation=cv2.INTER_NEAREST)
        cv2.circle(c, (half * scale + scale // 2,) * 2, 4 * scale, (0, 255, 255), 1)  # the true position
        out.append(np.pad(c, ((2, 2), (2, 2), (0, 0))))
    return np.concatenate(out, 1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img" / "hard-visibility.png")
    args = ap.parse_args(argv)
    import cv2

    print(f"{args.n:,} images each | vehicle signal < 100 / 150 / 200 | red left < 10 | median signal, red")
    kept = {}
    for name, ov in VARIANTS:
        sig, red, images, px, _ = measure(ov, args.n)
        kept[name] = (sig, images, px)
        shares = " / ".join(f"{np.mean(sig < t) * 100:5.2f} %" for t in (100, 150, 200))
        print(f"{name:44s} {shares} | {np.mean(red < 10) * 100:5.2f} % | {np.median(sig):.0f}, {np.median(red):.1f}")
    old = kept[BEFORE]
    worst = [int(i) for i in np.argsort(old[0])[:10]]
    rows = [_crops(kept[name][1], kept[name][2], worst) for name in (BEFORE, NOW, NO_JPEG)]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(np.concatenate(rows, 0), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {args.out} (rows: before the fix, the preset, without JPEG; signals before: "
          + ", ".join(f"{old[0][i]:.0f}" for i in worst) + ")")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

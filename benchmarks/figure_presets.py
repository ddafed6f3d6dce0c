"""Figure: the three rendering presets side by side (docs/img/difficulty-PRESET.png).

Usage: python benchmarks/figure_presets.py [--out-dir docs/img]

The five waypoints of configs/roundabout.yaml and a point on the north road, headings drawn
with seed 3, each image drawn by ``Renderer.render`` (randomization seed 3) at the camera's
64 x 64 px and enlarged 4x (bilinear), one row per preset. docs/perception-difficulty.md
shows them. Not a test.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from percopt_cli.core.config import load_config  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out-dir", type=Path, default=ROOT / "docs" / "img")
    args = ap.parse_args(argv)
    import cv2

    from percopt_cli.imaging.render import Renderer

    for preset in ("paper", "realistic", "hard"):
        cfg = load_config(ROOT / "configs" / "roundabout.yaml", [f"render.difficulty={preset}"])
        points = np.array([*cfg.scene.waypoints, [0.32, 0.7]], dtype=np.float64)
        theta = np.random.default_rng(3).uniform(-np.pi, np.pi, len(points))
        images = Renderer.from_config(cfg).render(np.column_stack([points, theta]), np.random.default_rng(3))
        tiles = [np.pad(cv2.resize(im, (256, 256), interpolation=cv2.INTER_LINEAR), ((8, 8), (8, 8), (0, 0)),
                        constant_values=255) for im in images]
        out = args.out_dir / f"difficulty-{preset}.png"
        cv2.imwrite(str(out), cv2.cvtColor(np.concatenate(tiles, 1), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

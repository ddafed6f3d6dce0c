"""Study: per-image features of many views of the same image, for choosing a confidence.

Usage: python benchmarks/study_views.py MODEL_DIR --seed S --n N --out FEATURES.npz [--threads 1]
           [--config configs/roundabout.yaml] [--images IMAGES.npz]

Renders ``N`` fresh images of the model's scene from ``SeedSequence(S, spawn_key=(7, chunk))``
(the stream ``percopt evaluate --fresh N --seed S`` renders), runs the network (eager fp32) on
each of the views below and writes, per image and view, the estimate mapped back to the
original image's pixels and the heatmap statistics. ``benchmarks/bench_confidence.py`` reads
two such files (a calibration seed and a test seed) and compares confidences on them.

Views: the identity; the 15 translations ``(dx, dy)`` in ``{0..3}^2`` (every phase of the
stride-4 patch grid, edges replicated); the horizontal and vertical flips and the transpose
(estimates mirrored back). Not a test.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SHIFTS = [(dx, dy) for dy in range(4) for dx in range(4)]  # (0, 0) first: the identity
FLIPS = ["hflip", "vflip", "transpose"]


def flip(images: np.ndarray, kind: str) -> np.ndarray:
    if kind == "hflip":
        return np.ascontiguousarray(images[:, :, ::-1])
    if kind == "vflip":
        return np.ascontiguousarray(images[:, ::-1])
    return np.ascontiguousarray(images.transpose(0, 2, 1, 3))


def unflip(pixel: np.ndarray, kind: str, size: int) -> np.ndarray:
    p = pixel.copy()
    if kind == "hflip":
        p[:, 0] = size - 1 - p[:, 0]
    elif kind == "vflip":
        p[:, 1] = size - 1 - p[:, 1]
    else:
        p = p[:, ::-1].copy()
    return p


def stats(out: dict) -> dict:
    """Heatmap statistics of one view (before mapping back)."""
    import torch

    from percopt_cli.perception.confidence import peak_mass, window_mass

    p = out["prob"].double()
    logits = out["logits"].double()
    top2 = torch.topk(logits, 2, dim=-1).values
    ent = -(p * torch.log(p.clamp_min(1e-30))).sum(-1)
    wmass = window_mass(out).double() if "near" in out else torch.ones_like(ent)
    pmass2 = peak_mass(out).double()  # within RADIUS_PX = 2 px of the estimate
    loc = out["loc"].double()
    pix = out["pixel"].double()
    d2 = ((loc - pix.unsqueeze(1)) ** 2).sum(-1)
    far = (p * (d2 > 64.0)).sum(-1)  # mass more than 8 px from the estimate (a second mode)
    var = (p * d2).sum(-1)  # weighted spread about the estimate, px^2
    return {"wmass": wmass, "pmass2": pmass2, "pmax": p.max(-1).values, "gap": top2[:, 0] - top2[:, 1],
            "entropy": ent, "far": far, "var": var}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--n", type=int, default=20_000)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--images", type=Path, default=None, help="also keep the images and states here (.npy pair)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "roundabout.yaml")
    args = ap.parse_args(argv)

    import torch

    from percopt_cli.core.config import load_config
    from percopt_cli.perception.confidence import translate
    from percopt_cli.perception.estimators import NetworkEstimator
    from percopt_cli.perception.sources import KEY_EVAL, Sampler, stream

    torch.set_num_threads(args.threads)
    cfg = load_config(args.config, [])
    est = NetworkEstimator.load(args.model, cfg, backend="eager")
    size = cfg.camera.size
    t0 = time.perf_counter()
    batches = list(stream(Sampler(cfg), args.n, args.seed, KEY_EVAL))
    images = np.concatenate([b.images for b in batches])
    states = np.concatenate([b.states for b in batches])
    print(f"rendered {len(images)} in {time.perf_counter() - t0:.1f} s; load {os.getloadavg()}", flush=True)
    true_px = est._camera.world_to_pixel(states[:, :2])
    views = [f"s{dx}{dy}" for dx, dy in SHIFTS] + FLIPS
    res = {k: [] for k in ["pixel", "wmass", "pmass2", "pmax", "gap", "entropy", "far", "var"]}
    t0 = time.perf_counter()
    with torch.inference_mode():
        for i in range(0, len(images), 1024):
            chunk = images[i:i + 1024]
            per = {k: [] for k in res}
            for v in views:
                if v[0] == "s" and v[1:].isdigit():
                    dx, dy = int(v[1]), int(v[2])
                    out = est.forward(translate(chunk, dx, dy) if dx or dy else chunk)
                    pix = out["pixel"].double().numpy() - np.array([dx, dy], dtype=np.float64)
                else:
                    out = est.forward(flip(chunk, v))
                    pix = unflip(out["pixel"].double().numpy(), v, size)
                per["pixel"].append(pix)
                for k, val in stats(out).items():
                    per[k].append(val.numpy())
            for k in res:
                res[k].append(np.stack(per[k], axis=1))  # (n, V, ...)
            print(f"  {i + len(chunk)} images, {time.perf_counter() - t0:.0f} s; load {os.getloadavg()}", flush=True)
    np.savez_compressed(args.out, views=np.array(views), true_px=true_px, states=states,
                        **{k: np.concatenate(v) for k, v in res.items()})
    if args.images is not None:
        np.save(str(args.images) + ".images.npy", images)
        np.save(str(args.images) + ".states.npy", states)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

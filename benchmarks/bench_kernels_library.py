"""Do the compiled kernels earn their place? The renderer against the same pipeline in numpy, and gen-data.

Usage: python benchmarks/bench_kernels_library.py [--n 2046] [--reps 5] [--gen-n 20000]

For configs/paper.yaml and the default configs/roundabout.yaml (realistic):

1. in one process, CPU time per image of drawing ``--n`` images: percopt's renderer (the
   compiled loops of imaging/kernels.py and imaging/fx_kernels.py) against the same
   pipeline in numpy (the numpy formulations the tests check the kernels with:
   tests/test_kernels.py's paper effects, tests/fx_reference.py's realistic effects; the
   bytes are compared), alternately, ``--reps`` times; medians;
2. ``percopt gen-data CONFIG --n GEN_N --workers 1 --threads 1`` once, its CPU time per
   image (the user's job), and from it the job's CPU time with the numpy pipeline in place
   of the kernels (the job's time less the kernels' draw plus numpy's): the end-to-end
   ratio the kernels buy.

CPU time (user + system), not wall clock: the machine is shared. Prints the load.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import fx_reference  # noqa: E402
import test_kernels  # noqa: E402

from percopt_cli.core.config import load_config  # noqa: E402
from percopt_cli.imaging.render import Renderer  # noqa: E402


def _paper_slot(r, frame, eff) -> None:
    """One fused paper effect in numpy (tests/test_kernels.py's ``_reference``, one slot)."""
    out, n = frame.images, frame.images.shape[0]
    p = eff.prepare(frame)
    if eff.slot == "bg":
        out.reshape(n, -1)[:] = p["bank"][p["level"]]
    elif eff.slot == "discs":
        u, k, (h, w) = p["d_u"], p["d_k"], r.image_shape[:2]
        count = np.minimum((u[:, 0] * (k + 1)).astype(np.int64), k)
        blob = u[:, 1:].reshape(n, k, 4)
        cu, cv = (blob[..., 0] * w).astype(np.int64), (blob[..., 1] * h).astype(np.int64)
        far = np.hypot(cu - frame.pixels[:, :1], cv - frame.pixels[:, 1:2]) > p["d_keepout"]
        img, jj = np.nonzero((np.arange(k)[None, :] < count[:, None]) & far)
        b = blob[img, jj]
        radius = (p["d_rmin"] + (p["d_rmax"] - p["d_rmin"]) * b[:, 2]).astype(np.float32)
        pal = p["d_palette"]
        colour = pal[np.minimum((b[:, 3] * len(pal)).astype(np.int64), len(pal) - 1)]
        colour = frame.gain[img, None] * (colour - 128.0) + 128.0 + frame.offset[img, None]
        colour = np.clip(colour, p["d_margin"], 255 - p["d_margin"]).astype(np.float32)
        rows, cols = cv[img, jj], cu[img, jj]
        kk = np.arange(-p["half"], p["half"] + 1)
        alpha = np.clip(radius[:, None, None] + np.float32(0.5) - p["dist"][None], 0, 1).astype(np.float32)
        for j in range(k):
            m = jj == j
            test_kernels._blend(out, img[m], rows[m, None] + kk, cols[m, None] + kk, alpha[m], colour[m])
    elif eff.slot == "vehicle":
        alpha, rows, cols = r.vehicle_coverage(frame.pixels, frame.theta)
        test_kernels._blend(out, np.arange(n), rows, cols, alpha, p["colour"])
    elif eff.slot == "noise":
        win = np.lib.stride_tricks.sliding_window_view(p["noise_bank"], r.image_bytes)
        flat = out.reshape(n, -1)
        np.add(flat, win[p["noise_off"]], out=flat)


def _numpy_pipeline(r, states, rng):
    """The renderer's pipeline without the kernels: the numpy paper effects of tests/test_kernels.py and the
    numpy realistic effects of tests/fx_reference.py in place of their compiled pixel loops."""
    from percopt_cli.imaging.render import Frame

    n = states.shape[0]
    out = np.empty((n,) + r.image_shape, np.uint8)
    draws = r.split_draws(rng.random((n, r.n_draws)))
    frame = Frame(images=out, pixels=r.camera.world_to_pixel(states[:, :2]), theta=states[:, 2], draws=draws)
    for eff in r.effects:
        if eff.name in fx_reference.APPLY:
            fx_reference.APPLY[eff.name](eff, frame)
        elif getattr(eff, "slot", None) is not None:
            _paper_slot(r, frame, eff)
        else:
            eff.apply(frame)
    return out


def _cpu(fn) -> float:
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


def _job_cpu(config: str, n: int) -> float:
    """CPU seconds per image of ``percopt gen-data CONFIG --n N --workers 1 --threads 1`` (start-up included)."""
    with tempfile.TemporaryDirectory(prefix="bench-kl-") as tmp:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        subprocess.run([str(Path(sys.executable).with_name("percopt")), "gen-data", config, "--out",
                        str(Path(tmp) / "d"), "--n", str(n), "--workers", "1", "--threads", "1",
                        "--no-space-check"], cwd=ROOT, env=env, check=True, capture_output=True)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2046)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--gen-n", type=int, default=20000)
    a = ap.parse_args()
    for config in ("configs/paper.yaml", "configs/roundabout.yaml"):
        r = Renderer.from_config(load_config(ROOT / config))
        g = np.random.default_rng(0)
        st = np.c_[g.uniform(-0.9, 0.9, (a.n, 2)), g.uniform(-4, 4, a.n)]
        got, ref = r.render(st, np.random.default_rng(1)), _numpy_pipeline(r, st, np.random.default_rng(1))
        same = "same bytes" if np.array_equal(got, ref) else f"max difference {int(np.abs(got.astype(int) - ref).max())}"
        k, p = [], []
        for _ in range(a.reps):
            k.append(_cpu(lambda r=r, st=st: r.render(st, np.random.default_rng(1))) / a.n)
            p.append(_cpu(lambda r=r, st=st: _numpy_pipeline(r, st, np.random.default_rng(1))) / a.n)
        km, pm = statistics.median(k), statistics.median(p)
        print(f"{config} ({r.config.difficulty}), {a.n} images, CPU per image (medians of {a.reps}): compiled "
              f"{km * 1e6:.1f} us, numpy {pm * 1e6:.1f} us: {pm / km:.1f}x ({same}); load {os.getloadavg()[0]:.2f}",
              flush=True)
        job = _job_cpu(config, a.gen_n)
        print(f"  gen-data {config}, {a.gen_n} images: {job * 1e6:.1f} us CPU per image (start-up included); with "
              f"the numpy pipeline {(job - km + pm) * 1e6:.1f} us: the kernels make the job {(job - km + pm) / job:.2f}x "
              f"faster; load {os.getloadavg()[0]:.2f}", flush=True)


if __name__ == "__main__":
    main()

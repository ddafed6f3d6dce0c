"""Perception per difficulty preset: the network and the centroid baseline on the same images, and rendering speed.

Usage: python benchmarks/bench_perception.py [--n 5000] [--presets paper,realistic,hard]
           [--model PRESET=MODEL_DIR ...] [--naive-n 600] [--config configs/roundabout.yaml] [--threads 1]
           [--repeat 3] [--gen-n 40000] [--workers 2]

For each preset it renders N held-out images (states from the training distribution
X_tr, a seed no dataset uses) and prints, on those same images:

* rendering throughput of percopt with the preset's effects on, against two naive
  per-image cv2 loops in the same process: the gen-data benchmark's loop
  (benchmarks/bench_gen_data.py, paper effects only) and that loop plus the preset's
  effects done per image with cv2 (cv2.LUT, cv2.multiply, cv2.imencode/imdecode), and
  the ratios; percopt in memory in this process (``Renderer.render`` into an output
  buffer that is reused, as gen-data renders, and into a new array each time: the
  difference is the kernel zeroing the fresh pages of a 61 MB array), in memory in
  WORKERS processes at once (gen-data's configuration: each renders N images after its
  kernels are loaded, timed from a barrier to the last one's end) and end to end as
  ``percopt gen-data`` does it (GEN_N images on disk, SHA-256 included, WORKERS
  processes, start-up included: the gen-data benchmark's comparison); medians of REPEAT
  interleaved runs (the forked runs after the one-process ones: a fork makes the parent's
  buffer copy-on-write; the gen-data runs last, each between two ``sync``s: the kernel's
  flush of its writes would slow whatever runs next);
* the centroid baseline's error (mean, p99, max; pixels), eps_hat (split conformal,
  first half calibration, second half test, delta 0.01) and images/s;
* the same for the network when ``--model PRESET=DIR`` names a model trained on that
  preset's data (``percopt train``).

It also prints the load average it saw (the machine is shared: timings are noisy).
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
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_gen_data import naive_images  # noqa: E402

from percopt_cli.core.config import load_config  # noqa: E402
from percopt_cli.imaging.render import Renderer  # noqa: E402
from percopt_cli.perception.centroid import CentroidEstimator  # noqa: E402
from percopt_cli.perception.metrics import conformal_bound  # noqa: E402
from percopt_cli.world.sampling import sample_states, sampling_box  # noqa: E402


def naive_effects(images: np.ndarray, params: dict, rng: np.random.Generator) -> np.ndarray:
    """The preset's photometric effects and JPEG applied one image at a time with cv2 (the naive way)."""
    import cv2

    out = np.empty_like(images)
    for i in range(images.shape[0]):
        img = images[i]
        if "shadows" in params and rng.random() < params["shadows"]["probability"]:
            mask = np.full(img.shape, 255, np.uint8)
            c = (int(rng.uniform(0, 64)), int(rng.uniform(0, 64)))
            d = rng.uniform(0, 2 * math.pi)
            ln = params["shadows"]["length_px"]
            cv2.line(mask, c, (int(c[0] + ln * math.cos(d)), int(c[1] + ln * math.sin(d))),
                     (int(255 * (1 - params["shadows"]["strength"])),) * 3, 4, cv2.LINE_AA)
            img = cv2.multiply(img, mask, scale=1 / 255)
        if "white_balance" in params:
            g = 2 ** (params["white_balance"]["exposure"] * rng.uniform(-1, 1))
            lut = np.clip(np.arange(256)[:, None] * g * (1 + rng.uniform(-0.05, 0.05, 3)), 0, 255).astype(np.uint8)
            img = cv2.LUT(img, lut[:, None, :])
        if "sensor_noise" in params:
            p = params["sensor_noise"]
            sig = np.sqrt(p["read"] ** 2 + p["shot"] * img.astype(np.float32))
            img = np.clip(img + sig * rng.standard_normal(img.shape, dtype=np.float32), 0, 255).astype(np.uint8)
        if "jpeg" in params:
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, params["jpeg"]["quality"]])
            img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        out[i] = img
    return out


def _runs(seconds: list[float], n: int) -> str:
    return ", ".join(f"{n / x:,.0f}" for x in seconds)


def _parallel_render(r: Renderer, states: np.ndarray, workers: int) -> float:
    """Seconds for ``workers`` forked processes to render ``states`` each, at once (from a barrier)."""
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    bar, q = ctx.Barrier(workers), ctx.Queue()

    def work() -> None:
        out = np.empty((states.shape[0],) + r.image_shape, np.uint8)
        r.render(states[:64], np.random.default_rng(0), out=out[:64])  # first touch of the output, kernels warm
        bar.wait()
        t = time.perf_counter()
        r.render(states, np.random.default_rng(1), out=out)
        q.put((t, time.perf_counter()))

    procs = [ctx.Process(target=work) for _ in range(workers)]
    for p in procs:
        p.start()
    spans = [q.get() for _ in procs]
    for p in procs:
        p.join()
    return max(e for _, e in spans) - min(s for s, _ in spans)


def _gen_data(cfg, n: int, workers: int) -> float:
    """Seconds for ``write_dataset`` of n images (what ``percopt gen-data`` runs) into a temporary folder."""
    import shutil
    import tempfile

    from percopt_cli.io.dataset import write_dataset

    tmp = Path(tempfile.mkdtemp(prefix=".bench-perception-", dir=ROOT))
    try:
        os.sync()
        t = time.perf_counter()
        write_dataset(cfg, tmp / "data", n=n, workers=workers)
        return time.perf_counter() - t
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        os.sync()  # the flush done before anything else is timed


def stats(err_px: np.ndarray, seconds: float) -> dict:
    half = err_px.size // 2
    eps = conformal_bound(err_px[:half], 0.01)["eps_hat_m"]  # pixels in, pixels out
    test = err_px[half:]
    return {"mean": float(test.mean()), "p99": float(np.quantile(test, 0.99)), "max": float(test.max()),
            "eps_hat": eps, "ips": err_px.size / seconds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5000)
    ap.add_argument("--presets", default="paper,realistic,hard")
    ap.add_argument("--model", action="append", default=[], help="PRESET=MODEL_DIR (repeatable)")
    ap.add_argument("--naive-n", type=int, default=600)
    ap.add_argument("--config", default=str(ROOT / "configs" / "roundabout.yaml"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--gen-n", type=int, default=40_000, help="images for the end-to-end gen-data run (0: skip)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    models = dict(m.split("=", 1) for m in args.model)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    print(f"load average at start: {os.getloadavg()}")
    rows = []
    for preset in args.presets.split(","):
        cfg = load_config(args.config, [f"render.difficulty={preset}"])
        r = Renderer.from_config(cfg)
        rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 990_001]))
        box = sampling_box(r.scene, r.camera, r.vehicle_margin())
        st = sample_states(r.scene, box, cfg.dataset.r_tr, args.n, rng)
        r.render(st[:64], np.random.default_rng(0))  # warm-up: numba import and the cached kernels
        images = np.empty((args.n,) + r.image_shape, np.uint8)
        images.fill(0)  # the reused buffer's pages, touched once
        k = min(args.naive_n, args.n)
        t_r, t_new, t_nv, t_fx, t_gen, t_par = [], [], [], [], [], []
        for _ in range(max(1, args.repeat)):
            t = time.perf_counter()
            r.render(st, np.random.default_rng(1), out=images)
            t_r.append(time.perf_counter() - t)
            t = time.perf_counter()
            fresh = r.render(st, np.random.default_rng(1))
            t_new.append(time.perf_counter() - t)
            assert np.array_equal(fresh, images)
            del fresh
            t = time.perf_counter()
            naive = naive_images(cfg, st[:k], np.random.default_rng(2))
            t_nv.append(time.perf_counter() - t)
            t = time.perf_counter()
            naive_effects(naive, r.effect_params, np.random.default_rng(3))
            t_fx.append(t_nv[-1] + time.perf_counter() - t)
        # the forked runs after every one-process figure: after a fork the parent's pages are
        # copy-on-write, and its next write to each page of the reused buffer faults (~3 us
        # per image); gen-data last: its 1.2 GB of writes keep the kernel busy flushing
        for _ in range(max(1, args.repeat) if args.workers > 1 else 0):
            t_par.append(_parallel_render(r, st, args.workers))
        for _ in range(max(1, args.repeat) if args.gen_n > 0 else 0):
            t_gen.append(_gen_data(cfg, args.gen_n, args.workers))
        t_render, t_naive, t_naive_fx = (float(np.median(v)) for v in (t_r, t_nv, t_fx))
        ips = args.n / t_render
        print(f"\n[{preset}] effects: {', '.join(r.effect_names)}")
        print(f"  render in memory, 1 process: percopt {ips:,.0f} img/s | naive gen-data loop {k / t_naive:,.0f} img/s "
              f"(ratio {ips * t_naive / k:.1f}x) | naive loop + these effects per image {k / t_naive_fx:,.0f} img/s "
              f"(ratio {ips * t_naive_fx / k:.1f}x)  [medians of {len(t_r)}; {_runs(t_r, args.n)} img/s]")
        ips_new = args.n / float(np.median(t_new))
        print(f"  the same into a new array each time: {ips_new:,.0f} img/s = {ips_new * t_naive / k:.1f}x the naive "
              f"gen-data loop, {ips_new * t_naive_fx / k:.1f}x the naive loop + effects  [{_runs(t_new, args.n)} img/s]")
        if t_par:
            m = args.workers * args.n
            g = float(np.median(t_par))
            print(f"  render in memory, {args.workers} processes at once: {m / g:,.0f} img/s = "
                  f"{m / g * t_naive / k:.1f}x the naive gen-data loop, {m / g * t_naive_fx / k:.1f}x the naive loop "
                  f"+ effects  [runs {_runs(t_par, m)} img/s]")
        if t_gen:
            g = float(np.median(t_gen))
            print(f"  gen-data end to end ({args.gen_n:,} images on disk, {args.workers} workers, SHA-256): "
                  f"{args.gen_n / g:,.0f} img/s = {args.gen_n / g * t_naive / k:.1f}x the naive gen-data loop, "
                  f"{args.gen_n / g * t_naive_fx / k:.1f}x the naive loop + effects  [runs {_runs(t_gen, args.gen_n)} img/s]")
        mpp = r.camera.metres_per_pixel
        est = CentroidEstimator.from_config(cfg)
        t = time.perf_counter()
        pos = est.estimate(images)
        cen = stats(np.linalg.norm(pos - st[:, :2], axis=1) / mpp, time.perf_counter() - t)
        print(f"  centroid: mean {cen['mean']:.3f} px, p99 {cen['p99']:.3f} px, max {cen['max']:.2f} px, "
              f"eps_hat {cen['eps_hat']:.3f} px, {cen['ips']:,.0f} img/s")
        net = None
        if preset in models:
            import torch

            from percopt_cli.perception.estimators import NetworkEstimator

            torch.set_num_threads(args.threads)
            model = NetworkEstimator.load(Path(models[preset]), cfg)
            model.estimate(images[:64])
            t = time.perf_counter()
            pos = model.estimate(images)
            net = stats(np.linalg.norm(pos - st[:, :2], axis=1) / mpp, time.perf_counter() - t)
            print(f"  network:  mean {net['mean']:.3f} px, p99 {net['p99']:.3f} px, max {net['max']:.2f} px, "
                  f"eps_hat {net['eps_hat']:.3f} px, {net['ips']:,.0f} img/s; centroid p99 / network p99 = "
                  f"{cen['p99'] / net['p99']:.1f}x")
        rows.append((preset, ips, cen, net))
    print(f"\nload average at end: {os.getloadavg()}")


if __name__ == "__main__":
    main()

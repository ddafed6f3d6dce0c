"""Benchmark: the default perception model against the paper preset, same steps (or the same wall-clock cap).

Trains each preset on the same dataset for ``--steps`` steps (default ``train.steps``), or,
with ``--budget``, for as many of them as a wall-clock cap allows (a capped run is not
annealed: docs/perception.md, "Stopping by steps"), prints both validation
error curves, the held-out metrics (test split, capped at ``--test`` images), the ratio
of their max errors, batched inference throughput and batch-1 latency of the trained
default model, and the load average seen. Not a test: no assertion on timings.

    .venv/bin/python benchmarks/bench_train.py [--data DATA_DIR] [--n 94500] [--steps N] [--budget 5m]

Without ``--data`` a dataset of ``--n`` images is generated into a temporary directory
with the default config (gen-data's writer).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from percopt_cli.core.config import load_config  # noqa: E402


def _load() -> str:
    return "load avg " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="dataset directory (default: generate one)")
    ap.add_argument("--n", type=int, default=94_500, help="images to generate when --data is not given")
    ap.add_argument("--steps", type=int, default=None, help="training steps per preset (default train.steps)")
    ap.add_argument("--budget", default=None, help="optional wall-clock cap per preset (e.g. 90s, 5m)")
    ap.add_argument("--presets", default="default,paper", help="comma-separated presets; the first is the candidate")
    ap.add_argument("--test", type=int, default=5_000, help="held-out test images (train.max_test)")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--config", type=Path, default=None, help="experiment file (default: built-in defaults)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the model directories here")
    args = ap.parse_args(argv)

    import torch

    from percopt_cli.io.dataset import open_dataset, write_dataset
    from percopt_cli.perception.estimators import NetworkEstimator
    from percopt_cli.perception.train import parse_budget, train

    torch.set_num_threads(args.threads)
    budget_s = parse_budget(args.budget) if args.budget else None
    work = Path(tempfile.mkdtemp(prefix="bench_train_"))
    try:
        base = load_config(args.config, [f"train.max_test={args.test}"])
        data = args.data
        if data is None:
            data = work / "data"
            t0 = time.perf_counter()
            write_dataset(base, data, n=args.n, workers=min(2, args.threads), force=False)
            print(f"generated {args.n} images in {time.perf_counter() - t0:.1f} s ({_load()})")
        ds = open_dataset(data)
        print(f"dataset {data}: {ds.n} images {list(ds.image_shape)}; "
              f"{'cap ' + format(budget_s, '.0f') + ' s' if budget_s else 'no cap'} per preset; "
              f"{args.threads} threads; {_load()}")
        results = {}
        for preset in args.presets.split(","):
            cfg = load_config(args.config, [f"model.preset={preset}", f"train.max_test={args.test}"])
            out = work / f"model-{preset}"
            out.mkdir()
            t0 = time.perf_counter()
            r = train(cfg, ds, out, steps=args.steps, budget_s=budget_s)
            wall = time.perf_counter() - t0
            results[preset] = (r, out)
            print(f"\n[{preset}] {r.steps} steps ({r.stopped_by}), {r.epochs:.2f} epochs in {r.elapsed_s:.0f} s of training "
                  f"({wall:.0f} s with the final evaluation); {_load()}")
            print("  validation curve (epoch: mean px / max px):")
            for v in r.history["val"]:
                print(f"    {v['epoch']:>3} step {v['step']:>6}: {v['mean_px']:.4f} / {v['max_px']:.4f}")
            t = r.metrics["test"]
            print(f"  test ({t['n']} images): mean {t['mean_px']:.4f} px, median {t['median_px']:.4f}, "
                  f"p95 {t['p95_px']:.4f}, p99 {t['p99_px']:.4f}, max {t['max_px']:.4f} px "
                  f"(max {t['max_m'] * 1000:.3f} mm)")
            e = r.eps_hat
            if e["eps_hat_m"] is not None:
                print(f"  eps_hat {e['eps_hat_px']:.4f} px at {e['confidence']:.3g} (test coverage {e['test_coverage']:.4f})")
            if args.keep:
                args.keep.mkdir(parents=True, exist_ok=True)
                shutil.copytree(out, args.keep / out.name, dirs_exist_ok=True)

        names = list(results)
        cand = names[0]
        print("\nsummary (held-out test split)")
        print(f"  {'preset':<10} {'mean px':>9} {'median':>9} {'p95':>9} {'p99':>9} {'max px':>9}")
        for name in names:
            t = results[name][0].metrics["test"]
            print(f"  {name:<10} {t['mean_px']:9.4f} {t['median_px']:9.4f} {t['p95_px']:9.4f} "
                  f"{t['p99_px']:9.4f} {t['max_px']:9.4f}")
        for other in names[1:]:
            a = results[cand][0].metrics["test"]["max_px"]
            b = results[other][0].metrics["test"]["max_px"]
            print(f"  max-error ratio {other}/{cand}: {b / a:.1f}x (target >= 10x)")
        t = results[cand][0].metrics["test"]
        print(f"  targets for {cand}: mean {t['mean_px']:.4f} <= 0.1 px: {t['mean_px'] <= 0.1}; "
              f"max {t['max_px']:.4f} <= 0.5 px: {t['max_px'] <= 0.5}")

        # Inference speed of the candidate through the closed loop's estimator, at one
        # thread and at --threads (on a shared machine one thread is often faster).
        est = NetworkEstimator.load(results[cand][1], batch_size=256)
        images, _, _ = ds.read(np.arange(min(ds.n, 2048)))
        for th in sorted({1, args.threads}):
            torch.set_num_threads(th)
            est.estimate(images[:256])
            reps = max(1, images.shape[0] // 256)
            t0 = time.perf_counter()
            for i in range(reps):
                est.estimate(images[i * 256:(i + 1) * 256])
            rate = reps * 256 / (time.perf_counter() - t0)
            lat = []
            for i in range(200):
                t0 = time.perf_counter()
                est.estimate(images[i:i + 1])
                lat.append(time.perf_counter() - t0)
            print(f"  inference, {th} thread(s): {rate:,.0f} img/s at batch 256 (target >= 5,000); batch-1 latency "
                  f"median {1000 * float(np.median(lat)):.2f} ms, p90 {1000 * float(np.quantile(lat, 0.9)):.2f} ms "
                  f"(target <= 2 ms); {_load()}")
        torch.set_num_threads(args.threads)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark: the inference backends (perception/backends.py) against eager fp32, same network, one process.

Usage: python benchmarks/bench_inference.py [--model DIR | --budget 60s] [--threads 2] [--rounds 9]
           [--fresh 20000] [--backends eager,channels_last,jit,onnx,int8] [--config configs/roundabout.yaml]

1. The network: ``--model DIR`` (a ``percopt train`` output), else a default-preset model
   trained here on fresh images for ``--budget`` (the default config).
2. Speed, ``--threads`` torch threads (ONNX Runtime gets the same count): every backend
   on the same images, in ``--rounds`` interleaved rounds (a busy spell of the shared
   machine hits every backend alike); per backend the median seconds per forward pass,
   images/s and the ratio to eager's median. At batch 256 each sample is 3 passes; at
   batch 1 each is 200 passes on one thread (the estimator runs batches of at most 16
   images on one thread, perception/estimators.py ``SMALL_BATCH``). The load average
   is printed before and after.
3. Accuracy: ``--fresh`` fresh images of the model's own scene (the evaluate stream,
   seed 0) through ``NetworkEstimator.estimate_with_confidence`` on each backend: mean,
   p99, p99.9 and max error (px) against the true position, the shift of each against
   eager's, and the largest position difference to eager (``--fresh 0``: skipped).
4. What ``perception.backend: auto`` runs here (a fixed order), and its line.

Prints the CPU model, its AVX-512 / bf16 flags, torch's CPU capability and the
onnxruntime version. Not a test: no assertion.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from percopt_cli.core.config import load_config  # noqa: E402
from percopt_cli.core.machine import cpu_model  # noqa: E402


def _load() -> str:
    return "load " + " ".join(f"{x:.2f}" for x in os.getloadavg())



def _model(args, work: Path) -> Path:
    if args.model:
        return Path(args.model)
    from percopt_cli.perception.train import parse_budget, train

    cfg = load_config(args.config, [])
    out = work / "model"
    out.mkdir()
    r = train(cfg, None, out, budget_s=parse_budget(args.budget))
    print(f"[train] default preset, fresh images: {r.steps} steps in {r.elapsed_s:.0f} s; {_load()}")
    return out


def _speed(backends: dict, images: np.ndarray, rounds: int, reps: int, threads: int) -> dict[str, float]:
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    times: dict[str, list[float]] = {n: [] for n in backends}
    try:
        with torch.inference_mode():
            for b in backends.values():
                b(images)  # warm-up (jit and onnx optimize on the first call)
            for _ in range(rounds):
                for name, b in backends.items():
                    t0 = time.perf_counter()
                    for _ in range(reps):
                        b(images)
                    times[name].append((time.perf_counter() - t0) / reps)
    finally:
        torch.set_num_threads(old)
    return {n: float(np.median(t)) for n, t in times.items()}


def _print_speed(med: dict[str, float], n: int, threads: int) -> None:
    base = med["eager"]
    print(f"  {'backend':<14} {'ms/pass':>9} {'images/s':>10} {'x eager':>8}   ({n} images, {threads} thread(s))")
    for name, s in med.items():
        print(f"  {name:<14} {s * 1e3:9.3f} {n / s:10,.0f} {base / s:8.2f}")


def _accuracy(model_dir: Path, names: list[str], n: int, threads: int) -> None:
    import torch

    from percopt_cli.perception.estimators import NetworkEstimator
    from percopt_cli.perception.evaluate import evaluate_set
    from percopt_cli.perception.metrics import tail_summary
    from percopt_cli.perception.model import read_model_meta
    from percopt_cli.perception.sources import KEY_EVAL, Sampler, config_from_meta, stream

    torch.set_num_threads(threads)
    sampler = Sampler(config_from_meta(read_model_meta(model_dir)))
    res = {}
    for name in names:
        est = NetworkEstimator.load(model_dir, backend=name, batch_size=1024)
        res[name] = evaluate_set(est, stream(sampler, n, 0, KEY_EVAL), name)
    mpp = est._camera.metres_per_pixel
    ref = res["eager"]
    t0 = tail_summary(ref.errors_m, mpp)
    print(f"  {'backend':<14} {'mean':>7} {'p99':>7} {'p99.9':>7} {'max':>7} | {'d p99.9':>8} {'d max':>8} "
          f"{'max |x - eager|':>15} {'max |conf - eager|':>18}  (px, {n:,} fresh images)")
    for name, r in res.items():
        t = tail_summary(r.errors_m, mpp)
        d = np.linalg.norm(r.est_px - ref.est_px, axis=1).max()
        dc = np.abs(r.confidence - ref.confidence).max()
        print(f"  {name:<14} {t['mean_px']:7.3f} {t['p99_px']:7.3f} {t['p99.9_px']:7.3f} {t['max_px']:7.2f} | "
              f"{t['p99.9_px'] - t0['p99.9_px']:+8.4f} {t['max_px'] - t0['max_px']:+8.4f} {d:15.2e} {dc:18.2e}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=None)
    p.add_argument("--budget", default="60s", help="training budget when no --model is given")
    p.add_argument("--config", default=str(ROOT / "configs" / "roundabout.yaml"))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--fresh", type=int, default=20000)
    p.add_argument("--backends", default=None, help="comma-separated (default: every one available here)")
    args = p.parse_args()

    import torch

    from percopt_cli.perception import backends as B
    from percopt_cli.perception.estimators import _calibration_images
    from percopt_cli.perception.model import load_model_dir

    flags = B.cpu_flags()
    try:
        import onnxruntime

        ort = onnxruntime.__version__
    except ImportError:
        ort = "not installed"
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; avx2 {'avx2' in flags}, avx512f {'avx512f' in flags}, "
          f"bf16 {any(f in flags for f in B.BF16_FLAGS)}; torch {torch.__version__} "
          f"({torch.backends.cpu.get_cpu_capability()}), onnxruntime {ort}; {_load()}")
    with tempfile.TemporaryDirectory() as tmp:
        model_dir = _model(args, Path(tmp))
        model, meta = load_model_dir(model_dir)
        torch.set_num_threads(args.threads)
        wanted = args.backends.split(",") if args.backends else list(B.NAMES)
        backends = {}
        for name in ["eager", *[n for n in wanted if n != "eager"]]:
            why = B.unavailable(name, arch=model.arch)
            if why:
                print(f"  {name}: not run ({why})")
                continue
            t0 = time.perf_counter()
            cal = _calibration_images(meta, model_dir) if name == "int8" else None
            backends[name] = B.build(name, model, calibration=cal)
            print(f"  {name}: built in {time.perf_counter() - t0:.2f} s")
        from percopt_cli.perception.sources import KEY_EVAL, Sampler, config_from_meta, stream

        images = next(stream(Sampler(config_from_meta(meta)), 256, 1, KEY_EVAL)).images
        print(f"\n[batch 256] {_load()}")
        _print_speed(_speed(backends, images, args.rounds, 3, args.threads), 256, args.threads)
        print(f"[batch 1] {_load()}")
        _print_speed(_speed(backends, images[:1], args.rounds, 200, 1), 1, 1)
        print(f"  {_load()}")
        torch.set_num_threads(args.threads)
        print(f"\n[auto] {B.Choice(B.auto_name(), None).line()}")
        if args.fresh > 0:
            print(f"\n[accuracy] {_load()}")
            _accuracy(model_dir, list(backends), args.fresh, args.threads)
            print(f"  {_load()}")


if __name__ == "__main__":
    main()

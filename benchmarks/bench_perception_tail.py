"""Benchmark: the perception tail after the default budgeted training, fresh-image mode against a fixed dataset.

Usage: python benchmarks/bench_perception_tail.py [--budget 5m] [--fresh 20000] [--data-n 94500]
           [--episodes 100] [--horizon 600] [--threads 2] [--config configs/roundabout.yaml]
           [--skip dataset,hard,loop] [--keep DIR] [--set KEY=VALUE ...]

In one process, on the same machine and with the same wall-clock budget each:

1. ``percopt train CONFIG`` as a user runs it (fresh images rendered as training goes);
2. the fixed-dataset mode: ``gen-data`` of ``--data-n`` images (time reported apart), then
   ``train --data`` with the same budget;
3. both models on the same ``--fresh`` fresh default-scene images (a seed no training
   uses): mean, p50, p99, p99.9, max, shares above 1 and 2 px, side by side, and what the
   default ``perception.reject_below`` holds back (rejected share, accepted p99.9 / max);
4. the ``hard`` preset trained the same way (fresh mode, same budget) on ``--fresh`` hard
   images;
5. the closed loop: ``percopt simulate`` with the fresh-mode model, ``--episodes`` x
   ``--horizon`` samples (diverged episodes, faults and held steps, perception error on
   acting steps where summary.json reports it, final ``|z|``, minimum clearance).

It prints the targets of issue 13 next to the measurements, the steps each training ran
(a busy machine trains fewer steps in the same wall-clock budget: the load average is
printed at every stage) and the CPU model. A full run takes about 25 minutes on 2 cores;
``--budget 30s --fresh 2000 --data-n 6000 --episodes 4 --horizon 100`` checks it end to
end in about 4. Not a test: no assertion.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from percopt_cli.core.config import load_config  # noqa: E402
from percopt_cli.core.machine import cpu_model  # noqa: E402


def _load() -> str:
    return "load " + " ".join(f"{x:.2f}" for x in os.getloadavg())



def _train(cfg, ds, out: Path, budget_s: float, label: str):
    from percopt_cli.perception.train import train

    out.mkdir(parents=True)
    t0 = time.perf_counter()
    r = train(cfg, ds, out, budget_s=budget_s)
    print(f"[{label}] {r.steps} steps ({r.epochs:.2f} epochs of {'dataset.n' if ds is None else 'the dataset'}) in "
          f"{r.elapsed_s:.0f} s of training, {time.perf_counter() - t0:.0f} s with the held-out evaluation; "
          f"{_load()}", flush=True)
    return r


def _evaluate(model_dir: Path, cfg, n: int, label: str):
    from percopt_cli.perception.estimators import NetworkEstimator
    from percopt_cli.perception.evaluate import evaluate_set, summarize
    from percopt_cli.perception.sources import KEY_EVAL, Sampler, stream

    est = NetworkEstimator.load(model_dir, cfg)
    res = evaluate_set(est, stream(Sampler(cfg), n, 0, KEY_EVAL), label)
    summarize(res, est._camera.metres_per_pixel, 1e-4 if n >= 9999 else 0.01, est.meta.get("eps_hat_levels"),
              est.reject_below)  # (the config's, resolved: auto is the model's own)
    return res


def _f(v, spec: str) -> str:
    return format(v, spec) if v is not None else f"{'-':>{spec.split('.')[0]}}"


def _row(name: str, s: dict) -> str:
    t, a = s["tail"], s["confidence"]["at_reject_below"]
    return (f"  {name:<22} {t['mean_px']:7.3f} {t['p50_px']:7.3f} {t['p99_px']:7.3f} {t['p99.9_px']:7.2f} "
            f"{t['max_px']:7.2f} {t['share_over_1px']:7.2%} {t['share_over_2px']:7.2%} | "
            f"{a['rejected_share']:7.2%} {_f(a['p99.9_px'], '7.3f')} {_f(a['max_px'], '7.3f')}")


def _table(rows: list[tuple[str, dict]], reject_below: float) -> None:
    print(f"  {'':<22} {'mean':>7} {'p50':>7} {'p99':>7} {'p99.9':>7} {'max':>7} {'>1px':>7} {'>2px':>7} | "
          f"reject_below {reject_below:g}: {'held':>7} {'p99.9':>7} {'max':>7}  (px)")
    for name, s in rows:
        print(_row(name, s))


def _loop(model_dir: Path, args, work: Path) -> None:
    out = work / "run"
    cmd = [sys.executable, "-m", "percopt_cli", "simulate", str(args.config or ROOT / "configs/roundabout.yaml"),
           "--model", str(model_dir), "--out", str(out), "--threads", str(args.threads),
           "--set", "perception.kind=network", "--set", f"simulation.episodes={args.episodes}",
           "--set", f"simulation.horizon={args.horizon}", "--set", "simulation.log_images=false",
           *sum((["--set", s] for s in args.set), [])]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    print(f"\n[closed loop] {args.episodes} episodes x {args.horizon} samples in {time.perf_counter() - t0:.0f} s "
          f"(exit {proc.returncode}); {_load()}")
    summary_path = out / "summary.json"
    if not summary_path.is_file():
        print("  no summary.json: " + (proc.stderr.strip().splitlines() or ["?"])[-1])
        return
    s = json.loads(summary_path.read_text())
    agg = s["loops"]["perception"]["aggregate"]
    steps = s["episodes"] * s["samples"]
    from percopt_cli.world.camera import Camera

    mpp = Camera.from_config(load_config(args.config, args.set).camera).metres_per_pixel
    held = agg.get("held")  # steps held: a low confidence (perception.reject_below) or the motion gate
    gated = agg.get("gated")  # of those, the motion gate's (perception.gate)
    acted = (agg.get("perception_error_acted_max") or {}).get("max")
    print(f"  diverged {agg['diverged']} of {agg['episodes']} (target 0); faults {agg['faults']} "
          f"({agg['faults'] / max(steps, 1):.2%} of {steps:,} steps)"
          + (f", held {held} ({(agg['faults'] + held) / max(steps, 1):.2%} with the faults; target <= 1%)"
             if held is not None else ", held steps: not reported by this simulate")
          + (f"; {gated} of the held steps by the motion gate" if gated is not None else ""))
    pe = acted if acted is not None else agg["perception_error_max"]["max"]
    which = "acting steps" if acted is not None else "every step (held ones included)"
    print(f"  largest perception error on {which}: {pe / mpp:.2f} px = {pe * 1000:.1f} mm (target <= 2 px)")
    print(f"  final |z| mean {agg['final_z']['mean'] * 1000:.2f} mm (target <= 5 mm; oracle "
          f"{s['loops']['oracle']['aggregate']['final_z']['mean'] * 1000:.3f} mm)")
    clear = min(v for v in agg["min_clearance"].values() if v is not None)
    print(f"  minimum clearance to any obstacle {clear * 1000:.2f} mm (target > 0: never inside)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", default="5m", help="training budget of each model (the default train.budget)")
    ap.add_argument("--fresh", type=int, default=20_000, help="fresh evaluation images per preset")
    ap.add_argument("--data-n", type=int, default=94_500, help="images of the fixed dataset (dataset.n)")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--horizon", type=int, default=600)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--config", type=Path, default=None, help="experiment (default configs/roundabout.yaml)")
    ap.add_argument("--skip", default="", help="comma-separated stages to skip: dataset, hard, loop")
    ap.add_argument("--keep", type=Path, default=None, help="keep the models and the run here")
    ap.add_argument("--set", action="append", default=[], help="config override for every stage (repeatable)")
    args = ap.parse_args(argv)
    args.config = args.config or ROOT / "configs" / "roundabout.yaml"
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}

    import torch

    from percopt_cli.perception.train import parse_budget

    torch.set_num_threads(args.threads)
    budget_s = parse_budget(args.budget)
    cfg = load_config(args.config, args.set)
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; torch {torch.__version__}, {args.threads} threads; "
          f"budget {budget_s:.0f} s per model; {_load()}", flush=True)
    work = Path(tempfile.mkdtemp(prefix="bench_tail_"))
    try:
        r_f = _train(cfg, None, work / "fresh", budget_s, "fresh images (percopt train CONFIG)")
        rows = [("fresh-image training", _evaluate(work / "fresh", cfg, args.fresh, "fresh").summary)]
        if "dataset" not in skip:
            from percopt_cli.io.dataset import open_dataset, write_dataset

            t0 = time.perf_counter()
            write_dataset(cfg, work / "data", n=args.data_n, workers=min(2, args.threads))
            print(f"[gen-data] {args.data_n:,} images in {time.perf_counter() - t0:.0f} s (not in the budget); "
                  f"{_load()}", flush=True)
            _train(cfg, open_dataset(work / "data"), work / "dataset", budget_s, f"fixed dataset of {args.data_n:,}")
            shutil.rmtree(work / "data")
            rows.append((f"fixed {args.data_n // 1000}k dataset", _evaluate(work / "dataset", cfg, args.fresh,
                                                                            "dataset").summary))
        print(f"\n{args.fresh:,} fresh images of {cfg.render.difficulty} ({_load()}):")
        _table(rows, cfg.perception.reject_below)
        s = rows[0][1]
        t, a = s["tail"], s["confidence"]["at_reject_below"]
        acc999, accmax = a["p99.9_px"], a["max_px"]
        print(f"  targets (fresh-image training): mean {t['mean_px']:.3f} <= 0.15: {t['mean_px'] <= 0.15}; p99 "
              f"{t['p99_px']:.3f} <= 1.0: {t['p99_px'] <= 1.0}; held {a['rejected_share']:.2%} <= 1%: "
              f"{a['rejected_share'] <= 0.01}; accepted p99.9 {_f(acc999, '.3f')} <= 1.0: "
              f"{acc999 is not None and acc999 <= 1.0}; accepted max {_f(accmax, '.3f')} <= 2.0: "
              f"{accmax is not None and accmax <= 2.0}")
        lv = s["eps_hat_levels"]
        print("  eps_hat on these images: " + "; ".join(
            f"delta {k}: {v['eps_hat_px']:.3f} px" if v["eps_hat_m"] is not None else f"delta {k}: needs {v['needed']:,}"
            for k, v in lv.items()))
        print(f"  the model's eps_hat covers: {s['model_eps_hat_coverage']}  (training: {r_f.steps} steps)")
        if "hard" not in skip:
            hcfg = load_config(args.config, [*args.set, "render.difficulty=hard"])
            _train(hcfg, None, work / "hard", budget_s, "hard preset, fresh images")
            h = _evaluate(work / "hard", hcfg, args.fresh, "hard").summary
            print(f"\n{args.fresh:,} fresh images of hard ({_load()}):")
            _table([("hard, fresh training", h)], hcfg.perception.reject_below)
            print(f"  target: p99 {h['tail']['p99_px']:.3f} <= 2 px: {h['tail']['p99_px'] <= 2.0}")
        if "loop" not in skip:
            _loop(work / "fresh", args, work)
        if args.keep:
            args.keep.mkdir(parents=True, exist_ok=True)
            for d in ("fresh", "dataset", "hard", "run"):
                if (work / d).exists():
                    shutil.copytree(work / d, args.keep / d, dirs_exist_ok=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"\ndone; {_load()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

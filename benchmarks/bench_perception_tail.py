"""Benchmark: the perception tail of the default training (stopped by steps), seed by seed, against the targets.

Usage: python benchmarks/bench_perception_tail.py [--seeds 0,1,2] [--hard-seed 0] [--models DIR]
           [--fresh 20000] [--episodes 100] [--horizon 600] [--threads 2] [--steps N]
           [--snapshots DIR --snapshot-fresh 10000 --figure docs/img/tail-vs-steps.png]
           [--config configs/roundabout.yaml] [--set KEY=VALUE ...]

For every seed, the model of ``percopt train CONFIG --seed S`` (read from ``--models
DIR/seed<S>`` when it is there, else trained here, by steps, ``--threads`` threads), then:

1. ``--fresh`` fresh default-scene images (a seed no training uses): everything
   ``percopt evaluate`` reports (mean, p50, p99, p99.9, max, shares over 1 and 2 px, eps_hat
   at every level and its coverage, what the model's own threshold ``perception.reject_below:
   auto`` holds back and the accepted tail);
2. the closed loop (``percopt simulate``, ``--episodes`` x ``--horizon``): the largest
   perception error on the steps acted on, the held share, diverged episodes, final ``|z|``.

With ``--hard-seed`` the hard preset trained the same way (``render.difficulty=hard``) on
``--fresh`` hard images. With ``--snapshots DIR`` (a model directory trained with
``train.snapshots``) the tail of each snapshot on ``--snapshot-fresh`` images, its own
threshold calibrated on its model's calibration stream (first ``--snapshot-fresh`` of
them), plotted against the steps (a snapshot is mid-schedule: its learning rate has not
annealed, so it is an upper bound of what a run of that many steps gives). Prints the
targets of issue 30 beside the values, the CPU model and the load at every stage. Not a
test: no assertion.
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

TARGETS = {"mean_px": 0.15, "p99_px": 1.0, "accepted_share": 0.99, "acc_p999_px": 1.0, "acc_max_px": 2.0,
           "loop_acted_px": 2.0, "loop_held": 0.01, "loop_diverged": 0, "loop_final_z_mm": 5.0}


def _load() -> str:
    return "load " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def _model(args, cfg, name: str, seed: int, sets: list[str]) -> Path:
    given = args.models / name if args.models else None
    if given is not None and (given / "model.json").is_file():
        t = json.loads((given / "model.json").read_text())["training"]
        print(f"[{name}] model {given}: {t['steps']:,} steps ({t['stopped_by']}), {t.get('threads')} threads", flush=True)
        return given
    from percopt_cli.io.train_job import train_model

    out = (args.models or Path(tempfile.mkdtemp(prefix="bench_tail_"))) / name
    t0 = time.perf_counter()
    r = train_model(load_config(args.config, [*args.set, *sets], seed=seed), out, steps=args.steps)
    print(f"[{name}] trained {r.steps:,} steps in {r.elapsed_s:.0f} s, {time.perf_counter() - t0:.0f} s with the "
          f"measurement; {_load()}", flush=True)
    return out


def evaluate(model_dir: Path, cfg, n: int, seed: int = 0, reject_below=None) -> dict:
    """What ``percopt evaluate MODEL --fresh n`` reports for the fresh set, at the model's own threshold."""
    from percopt_cli.perception.estimators import NetworkEstimator
    from percopt_cli.perception.evaluate import evaluate_set, summarize
    from percopt_cli.perception.sources import KEY_EVAL, Sampler, stream

    est = NetworkEstimator.load(model_dir, cfg.model_copy(update={"perception": cfg.perception.model_copy(
        update={"reject_below": "auto"})}))
    thr = est.reject_below if reject_below is None else reject_below
    res = evaluate_set(est, stream(Sampler(cfg), n, seed, KEY_EVAL), "fresh")
    return summarize(res, est._camera.metres_per_pixel, 1e-4 if n >= 9999 else 0.01, est.meta.get("eps_hat_levels"),
                     thr)


def _ok(v, limit, le=True) -> str:
    if v is None:
        return "-"
    return "yes" if (v <= limit if le else v >= limit) else "NO"


def tail_rows(s: dict) -> list[tuple[str, float | None, str]]:
    t, a = s["tail"], s["confidence"]["at_reject_below"]
    acc = 1 - a["rejected_share"]
    return [("mean px", t["mean_px"], f"<= 0.15 {_ok(t['mean_px'], 0.15)}"),
            ("p50 px", t["p50_px"], ""), ("p99 px", t["p99_px"], f"<= 1 {_ok(t['p99_px'], 1.0)}"),
            ("p99.9 px", t["p99.9_px"], ""), ("max px", t["max_px"], ""),
            ("share > 1 px", t["share_over_1px"], ""), ("share > 2 px", t["share_over_2px"], ""),
            ("reject_below (own)", s["confidence"]["reject_below"], ""),
            ("accepted share", acc, f">= 0.99 {_ok(acc, 0.99, le=False)}"),
            ("accepted p99.9 px", a["p99.9_px"], f"<= 1 {_ok(a['p99.9_px'], 1.0)}"),
            ("accepted max px", a["max_px"], f"<= 2 {_ok(a['max_px'], 2.0)}"),
            ("accepted > 2 px", a["accepted_over_2px"], "")]


def loop(model_dir: Path, args, out: Path, sets: list[str]) -> dict:
    cmd = [sys.executable, "-m", "percopt_cli", "simulate", str(args.config), "--model", str(model_dir),
           "--out", str(out), "--threads", str(args.threads), "--set", "perception.kind=network",
           "--set", "perception.reject_below=auto", "--set", f"simulation.episodes={args.episodes}",
           "--set", f"simulation.horizon={args.horizon}", "--set", "simulation.log_images=false",
           *sum((["--set", s] for s in [*args.set, *sets]), [])]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    if not (out / "summary.json").is_file():
        return {"error": (proc.stderr.strip().splitlines() or ["?"])[-1], "seconds": wall}
    s = json.loads((out / "summary.json").read_text())
    agg = s["loops"]["perception"]["aggregate"]
    steps = s["episodes"] * s["samples"]
    from percopt_cli.world.camera import Camera

    mpp = Camera.from_config(load_config(args.config, args.set).camera).metres_per_pixel
    acted = (agg.get("perception_error_acted_max") or {}).get("max")
    return {"acted_px": None if acted is None else acted / mpp, "held": (agg.get("held") or 0) / max(steps, 1),
            "faults": agg["faults"], "diverged": agg["diverged"], "episodes": agg["episodes"],
            "final_z_mm": agg["final_z"]["mean"] * 1000, "final_z_max_mm": agg["final_z"]["max"] * 1000,
            "seconds": wall}


def loop_rows(lp: dict) -> list[tuple[str, float | None, str]]:
    if "error" in lp:
        return [("loop", None, lp["error"])]
    return [("loop: acted-on max px", lp["acted_px"], f"<= 2 {_ok(lp['acted_px'], 2.0)}"),
            ("loop: held share", lp["held"], f"<= 0.01 {_ok(lp['held'], 0.01)}"),
            ("loop: diverged", lp["diverged"], f"0 {_ok(lp['diverged'], 0)}"),
            ("loop: final |z| mean mm", lp["final_z_mm"], f"<= 5 {_ok(lp['final_z_mm'], 5.0)}"),
            ("loop: final |z| max mm", lp["final_z_max_mm"], "")]


def print_table(columns: dict[str, list[tuple[str, float | None, str]]]) -> None:
    names = list(columns)
    print(f"  {'':<26}" + "".join(f"{n:>22}" for n in names))
    for i, (label, _, _) in enumerate(next(iter(columns.values()))):
        cells = []
        for n in names:
            _, v, target = columns[n][i]
            txt = "-" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))
            cells.append(f"{txt + ((' ' + target.split(' ')[-1]) if target else ''):>22}")
        target = next((columns[n][i][2] for n in names if columns[n][i][2]), "")
        print(f"  {label:<26}" + "".join(cells) + (f"   target {' '.join(target.split(' ')[:-1])}" if target else ""))


def snapshots(args, cfg) -> None:
    """Tail against steps: every snapshot of ``--snapshots`` (and the final model), its own calibrated threshold."""
    import numpy as np
    import torch

    from percopt_cli.perception.estimators import NetworkEstimator
    from percopt_cli.perception.evaluate import evaluate_set, reject_summary
    from percopt_cli.perception.sources import KEY_EVAL, Sampler, config_from_meta, stream
    from percopt_cli.perception.train import threshold_record

    src = args.snapshots
    meta = json.loads((src / "model.json").read_text())
    key = meta["calibration"]
    n = args.snapshot_fresh
    steps = sorted(int(p.stem.split("-")[1]) for p in (src / "snapshots").glob("step-*.pt"))
    rows = []
    work = Path(tempfile.mkdtemp(prefix="bench_snap_"))
    try:
        for s in [*steps, meta["training"]["steps"]]:
            d = work / f"step-{s}"
            d.mkdir()
            (d / "model.json").write_text((src / "model.json").read_text())
            weights = src / "snapshots" / f"step-{s}.pt" if s in steps else src / "model.pt"
            shutil.copy(weights, d / "model.pt")
            est = NetworkEstimator.load(d, cfg, backend="eager")
            mcfg = config_from_meta(meta)
            cal = evaluate_set(est, stream(Sampler(mcfg), min(n, key["n"]), key["seed"], *key["spawn_key"]), "cal")
            rec = threshold_record(cal.errors_px, cal.confidence)
            fr = evaluate_set(est, stream(Sampler(cfg), n, 0, KEY_EVAL), "fresh")
            a = reject_summary(fr.errors_px, fr.confidence, rec["reject_below"])
            px = fr.errors_px
            rows.append({"steps": s, "mean": float(px.mean()), "p99": float(np.quantile(px, 0.99)),
                         "p999": float(np.quantile(px, 0.999)), "max": float(px.max()), "held": a["rejected_share"],
                         "acc_max": a["max_px"], "acc_p999": a["p99.9_px"]})
            r = rows[-1]
            print(f"  step {s:>6,}: mean {r['mean']:.3f} p99 {r['p99']:.3f} p99.9 {r['p999']:.3f} max {r['max']:.2f} | "
                  f"own threshold {rec['reject_below']:.4g}: held {r['held']:.2%}, accepted p99.9 "
                  f"{r['acc_p999'] if r['acc_p999'] is None else round(r['acc_p999'], 3)}, accepted max "
                  f"{r['acc_max'] if r['acc_max'] is None else round(r['acc_max'], 3)}  ({_load()})", flush=True)
            del est
            torch.set_num_threads(args.threads)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    (args.figure.with_suffix(".json")).write_text(json.dumps(rows, indent=1) + "\n")
    _plot(rows, args.figure, n)


def _plot(rows: list[dict], path: Path, n: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    x = [r["steps"] for r in rows]
    for k, lab in (("p99", "p99 (all images)"), ("p999", "p99.9 (all images)"), ("acc_max", "accepted max (own threshold)")):
        ax.plot(x, [r[k] if r[k] is not None else float("nan") for r in rows], "o-", label=lab)
    ax.axhline(1.0, color="grey", ls=":", lw=1)
    ax.axhline(2.0, color="grey", ls="--", lw=1)
    ax.set_yscale("log")
    ax.set_xlabel("training steps (batch 64)")
    ax.set_ylabel("position error, px")
    ax.set_title(f"tail on {n:,} fresh default-scene images")
    ax.legend(fontsize=8)
    ax2.plot(x, [100 * r["held"] for r in rows], "o-", color="C3")
    ax2.axhline(1.0, color="grey", ls=":", lw=1)
    ax2.set_xlabel("training steps (batch 64)")
    ax2.set_ylabel("held at the own threshold, %")
    ax2.set_title("what the gate holds")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"  figure {path}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--hard-seed", type=int, default=None, help="also the hard preset, this seed")
    ap.add_argument("--models", type=Path, default=None, help="read (or write) models as DIR/seed<S>, DIR/hard<S>")
    ap.add_argument("--steps", type=int, default=None, help="training steps (default train.steps)")
    ap.add_argument("--fresh", type=int, default=20_000, help="fresh evaluation images per model")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--horizon", type=int, default=600)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--skip-loop", action="store_true")
    ap.add_argument("--snapshots", type=Path, default=None, help="a model directory with snapshots/: tail vs steps")
    ap.add_argument("--snapshot-fresh", type=int, default=10_000)
    ap.add_argument("--figure", type=Path, default=ROOT / "docs" / "img" / "tail-vs-steps.png")
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "roundabout.yaml")
    ap.add_argument("--set", action="append", default=[], help="config override for every stage (repeatable)")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    cfg = load_config(args.config, args.set)
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; torch {torch.__version__}, {args.threads} threads; "
          f"{_load()}", flush=True)
    if args.snapshots:
        snapshots(args, cfg)
        return 0
    columns, work = {}, Path(tempfile.mkdtemp(prefix="bench_loop_"))
    try:
        runs = [(f"seed{s}", int(s), []) for s in args.seeds.split(",") if s.strip()]
        if args.hard_seed is not None:
            runs.append((f"hard{args.hard_seed}", args.hard_seed, ["render.difficulty=hard"]))
        for name, seed, sets in runs:
            d = _model(args, cfg, name, seed, sets)
            ecfg = load_config(args.config, [*args.set, *sets])
            t0 = time.perf_counter()
            s = evaluate(d, ecfg, args.fresh)
            print(f"[{name}] {args.fresh:,} fresh images in {time.perf_counter() - t0:.0f} s; {_load()}", flush=True)
            rows = tail_rows(s)
            lv = s["eps_hat_levels"]
            rows += [(f"eps_hat px, delta {k}", v["eps_hat_px"], "") for k, v in lv.items()]
            rows += [(f"stored eps covers, {k}", v, "") for k, v in (s.get("model_eps_hat_coverage") or {}).items()]
            if not args.skip_loop and not sets:
                lp = loop(d, args, work / name, sets)
                print(f"[{name}] loop {args.episodes} x {args.horizon} in {lp['seconds']:.0f} s; {_load()}", flush=True)
                rows += loop_rows(lp)
            columns[name] = rows
            print(json.dumps({"model": name, "rows": [(a, b) for a, b, _ in rows]}), flush=True)
        width = max(len(v) for v in columns.values())
        for v in columns.values():
            v += [("", None, "")] * (width - len(v))
        print(f"\n{args.fresh:,} fresh images per model, {args.episodes} loop episodes ({_load()}):")
        print_table(columns)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"\ndone; {_load()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

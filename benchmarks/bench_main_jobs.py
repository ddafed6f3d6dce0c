"""A user's three main jobs end to end, this tree against another (``--base``), one run, alternating.

Usage: python benchmarks/bench_main_jobs.py --base ROOT [--model DIR] [--reps 3] [--n 2000]
           [--train-n 4000] [--episodes 20] [--horizon 300] [--jobs gen,train,sim] [--threads 1]

Each measurement is a fresh ``percopt`` process (the shared venv's entry point with the
tree first on ``PYTHONPATH``), so it pays what a user pays: start-up, loading the compiled
kernels from numba's cache (one untimed run per tree first fills it) and the job.

* ``gen``: ``percopt gen-data --n N --workers 1`` of the default scene (configs/roundabout.yaml,
  render.difficulty ``realistic``); wall seconds -> images/s; the datasets' image files of the
  two trees are compared byte for byte (same config and seed).
* ``train``: ``percopt train --epochs 1`` on ``--train-n`` fresh images (rendered as it trains;
  calibration and test sets scaled down with it); optimizer steps (``model.json``) per
  minute of the whole command.
* ``sim``: ``percopt simulate --model DIR --episodes E`` with ``perception.kind: network`` and
  ``perception.backend: auto`` (what each tree's auto picks is printed); wall seconds ->
  sample-steps/s; the trajectories of the two trees are compared.

Medians over ``--reps`` interleaved repetitions, the ratio this / base by wall clock and by
CPU time (user + system of the process and its threads: the figure a busy shared machine
disturbs least), the CPU and the load average before and after each measurement.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PERCOPT = str(Path(sys.executable).with_name("percopt"))


def _load() -> str:
    return "/".join(f"{x:.2f}" for x in os.getloadavg())


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip() + f", {os.cpu_count()} logical CPUs"
    except OSError:
        pass
    return "unknown CPU"


def _cpu_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(tree: Path, args: list[str], threads: int) -> tuple[float, float, str]:
    """Wall and CPU seconds (user + system, its threads and children) of one ``percopt`` process, and its output."""
    env = {**os.environ, "PYTHONPATH": str(tree), "PERCOPT_THREADS": str(threads)}
    c0, t0 = _cpu_children(), time.perf_counter()
    p = subprocess.run([PERCOPT, *args], cwd=tree, env=env, capture_output=True, text=True)
    dt, cpu = time.perf_counter() - t0, _cpu_children() - c0
    if p.returncode not in (0, 1):
        raise SystemExit(f"{tree}: percopt {' '.join(args)} failed ({p.returncode}):\n{p.stderr[-2000:]}")
    return dt, cpu, p.stdout + p.stderr


def _digest(folder: Path, patterns: tuple[str, ...]) -> str:
    h = hashlib.sha256()
    for pat in patterns:
        for f in sorted(folder.rglob(pat)):
            h.update(f.relative_to(folder).as_posix().encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def _gen(tree: Path, out: Path, a) -> dict:
    dt, cpu, _ = _run(tree, ["gen-data", "configs/roundabout.yaml", "--out", str(out), "--n", str(a.n), "--workers",
                             "1", "--threads", str(a.threads), "--force", "--no-space-check"], a.threads)
    return {"s": dt, "cpu": cpu, "rate": a.n / dt, "cpu_rate": a.n / cpu,
            "digest": _digest(out, ("*.npy", "*.npz", "*.bin", "*.jpg", "*.png"))}


def _train(tree: Path, out: Path, a) -> dict:
    dt, cpu, _ = _run(tree, ["train", "configs/roundabout.yaml", "--out", str(out), "--epochs", "1", "--threads",
                             str(a.threads), "--quiet", "--force", "--no-space-check", "--set", f"dataset.n={a.train_n}",
                             "--set", f"train.calibration={a.train_n // 4}", "--set", f"train.max_test={a.train_n // 8}"],
                      a.threads)
    steps = _find(json.loads((out / "model.json").read_text()), "steps")
    return {"s": dt, "cpu": cpu, "steps": steps, "rate": 60.0 * steps / dt, "cpu_rate": 60.0 * steps / cpu}


def _find(d, key):
    """The first value under ``key`` anywhere in a nested dict (model.json's layout differs between trees)."""
    if isinstance(d, dict):
        if key in d and isinstance(d[key], (int, float)):
            return d[key]
        for v in d.values():
            r = _find(v, key)
            if r is not None:
                return r
    return None


def _sim(tree: Path, out: Path, a) -> dict:
    dt, cpu, text = _run(tree, ["simulate", "configs/roundabout.yaml", "--out", str(out), "--model", str(a.model),
                           "--episodes", str(a.episodes), "--threads", str(a.threads), "--force", "--no-space-check",
                           "--set", "perception.kind=network", "--set", "perception.backend=auto",
                           "--set", f"simulation.horizon={a.horizon}"], a.threads)
    picked = next((ln.strip() for ln in text.splitlines() if "inference backend" in ln), "?")
    return {"s": dt, "cpu": cpu, "rate": a.episodes * a.horizon / dt, "cpu_rate": a.episodes * a.horizon / cpu,
            "digest": _digest(out, ("*.npz", "*.npy", "*.mcap")),
            "backend": picked[:140]}


JOBS = {"gen": (_gen, "images/s"), "train": (_train, "steps/min"), "sim": (_sim, "sample-steps/s")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, required=True)
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--train-n", type=int, default=4000, help="fresh images of the one training epoch")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--horizon", type=int, default=300)
    ap.add_argument("--jobs", default="gen,train,sim")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    jobs = [j for j in a.jobs.split(",") if j]
    if "sim" in jobs and a.model is None:
        raise SystemExit("--model DIR is needed for the sim job")
    trees = {"base": a.base.resolve(), "this": ROOT}
    print(f"CPU: {_cpu()}; threads {a.threads}; base {trees['base']}; this {ROOT}")
    tmp = Path(tempfile.mkdtemp(prefix="bench-main-"))
    try:
        for name, tree in trees.items():  # fill each tree's numba cache: no timed run compiles
            _run(tree, ["gen-data", "configs/roundabout.yaml", "--out", str(tmp / f"warm-{name}"), "--n", "64",
                        "--workers", "1", "--threads", "1", "--force", "--no-space-check"], 1)
        for job in jobs:
            fn, unit = JOBS[job]
            res: dict[str, list[dict]] = {k: [] for k in trees}
            for r in range(a.reps):
                for name, tree in (trees.items() if r % 2 == 0 else reversed(trees.items())):
                    before = _load()
                    m = fn(tree, tmp / f"{job}-{name}", a)
                    m["load"] = f"{before} -> {_load()}"
                    res[name].append(m)
                    print(f"  {job} {name} rep {r}: {m['rate']:.4g} {unit} ({m['s']:.1f} s wall), {m['cpu_rate']:.4g} "
                          f"per CPU second-equivalent ({m['cpu']:.1f} s CPU); load {m['load']}"
                          + (f"; {m['backend']}" if "backend" in m else ""), flush=True)
            med = {k: statistics.median(x["rate"] for x in v) for k, v in res.items()}
            cmed = {k: statistics.median(x["cpu_rate"] for x in v) for k, v in res.items()}
            same = ""
            if "digest" in res["base"][0]:
                same = "; outputs " + ("byte-identical" if res["base"][0]["digest"] == res["this"][0]["digest"]
                                       else f"DIFFER ({res['base'][0]['digest']} vs {res['this'][0]['digest']})")
            print(f"{job}: base {med['base']:.4g}, this {med['this']:.4g} {unit} by wall clock (medians of {a.reps}), "
                  f"ratio this/base {med['this'] / med['base']:.3f}; by CPU time {cmed['this'] / cmed['base']:.3f}{same}",
                  flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()

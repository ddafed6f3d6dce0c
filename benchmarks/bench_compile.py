"""First-use compile time of the renderer's kernels: each preset drawn once with an empty numba cache.

Usage: python benchmarks/bench_compile.py [--base ROOT] [--runs 3] [--presets paper,realistic,hard] [--command-only]

A cold cache is measured in a fresh process (numba's compiled code lives in the process;
its disk cache goes to an empty ``NUMBA_CACHE_DIR``): the process builds the renderer of
each preset in turn (the default experiment, ``render.difficulty`` set) and draws 256
images, timing each preset's first block in wall and CPU seconds (later presets only
compile what the earlier ones did not) and counting the numba specializations compiled
(``numba.core.event``'s ``numba:compile`` events). A second process on the same cache
then times loading the compiled kernels instead. Compilation runs on one core, so the CPU
seconds are the better figure on a shared machine; both are printed, with the load.

With ``--base ROOT`` (a checkout of an earlier commit, e.g. ``/work/base``; the flat
layout of before the subpackages is understood too), ROOT's tree and this one are
measured alternately, ``--runs`` times each, and the medians are printed side by side.
One process per measurement, not one process for both: a cold compile can only be
measured in a process that has not compiled yet.

Then the first use as a user meets it: ``python -m percopt_cli.imaging.warm`` (what ``make
install`` runs) with an empty cache, the whole command's wall time and CPU time (any worker
processes included), each tree alternately, ``--runs`` times each.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, sys, time
import numpy as np
from numba.core import event

class Count(event.Listener):
    def __init__(self):
        self.depth, self.n = 0, 0
    def on_start(self, ev):
        self.depth += 1
        self.n += 1
    def on_end(self, ev):
        self.depth -= 1

count = Count()
event.register("numba:compile", count)
if sys.argv[2] == "flat":  # the layout of before the subpackages
    from percopt_cli.config import ExperimentConfig
    from percopt_cli.render import Renderer
else:
    from percopt_cli.core.config import ExperimentConfig
    from percopt_cli.imaging.render import Renderer
out = {}
for preset in sys.argv[1].split(","):
    cfg = ExperimentConfig()
    cfg.render.difficulty = preset
    r = Renderer.from_config(cfg)
    rng = np.random.default_rng(0)
    states = np.column_stack([rng.uniform(-0.9, 0.9, (256, 2)), rng.uniform(-np.pi, np.pi, 256)])
    n0, w0, c0 = count.n, time.perf_counter(), time.process_time()
    r.render(states, np.random.default_rng(1))
    out[preset] = {"wall": time.perf_counter() - w0, "cpu": time.process_time() - c0, "compiled": count.n - n0}
out["source"] = Renderer.__module__ and sys.modules[Renderer.__module__].__file__
print(json.dumps(out))
"""


def measure(root: Path, presets: str, cache: Path) -> dict:
    """One child process drawing ``presets`` with the tree at ``root`` and the numba cache ``cache``."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), PYTHONPATH=str(root), OPENBLAS_NUM_THREADS="1")
    # (the layout named explicitly: an editable install's import hook would serve modules
    # missing from ROOT, such as percopt_cli.core, from the installed tree)
    layout = "packages" if (root / "percopt_cli" / "imaging").is_dir() else "flat"
    res = subprocess.run([sys.executable, "-c", CHILD, presets, layout], cwd=root, env=env, capture_output=True,
                         text=True)
    if res.returncode != 0:
        raise SystemExit(f"{root}: the child failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def cold_and_warm(root: Path, presets: str) -> tuple[dict, dict]:
    with tempfile.TemporaryDirectory(prefix="numba-cache-") as tmp:
        cold = measure(root, presets, Path(tmp))
        warm = measure(root, presets, Path(tmp))
    return cold, warm


def command(root: Path, threads: int) -> dict:
    """``python -m percopt_cli.imaging.warm`` at ``root`` with an empty cache: wall and CPU seconds (children included)."""
    with tempfile.TemporaryDirectory(prefix="numba-cache-") as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=tmp, PYTHONPATH=str(root), OPENBLAS_NUM_THREADS="1",
                   PERCOPT_THREADS=str(threads))
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        res = subprocess.run([sys.executable, "-m", "percopt_cli.imaging.warm"], cwd=root, env=env,
                             capture_output=True, text=True)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if res.returncode != 0:
        raise SystemExit(f"{root}: the warm-up failed:\n{res.stderr[-3000:]}")
    cpu = after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime
    return {"wall": wall, "cpu": cpu, "said": res.stdout.strip().splitlines()[-1]}


def summary(runs: list[tuple[dict, dict]], presets: list[str]) -> dict[str, float]:
    """Medians over the runs: per preset cold cpu / wall, totals, warm total, specializations."""
    out: dict[str, float] = {}
    for p in presets:
        out[f"{p} cpu"] = statistics.median(c[p]["cpu"] for c, _ in runs)
        out[f"{p} wall"] = statistics.median(c[p]["wall"] for c, _ in runs)
        out[f"{p} compiled"] = statistics.median(c[p]["compiled"] for c, _ in runs)
    out["total cpu"] = statistics.median(sum(c[p]["cpu"] for p in presets) for c, _ in runs)
    out["total wall"] = statistics.median(sum(c[p]["wall"] for p in presets) for c, _ in runs)
    out["cache load wall"] = statistics.median(sum(w[p]["wall"] for p in presets) for _, w in runs)
    return out


def presets_part(args, trees: dict, presets: list[str]) -> None:
    """The first part: each preset's first use in one process, the trees alternately."""
    runs: dict[str, list] = {k: [] for k in trees}
    for i in range(args.runs):
        for name, root in (reversed(trees.items()) if i % 2 else trees.items()):
            runs[name].append(cold_and_warm(root, args.presets))
            c = runs[name][-1][0]
            if not c.pop("source").startswith(str(root)):  # pragma: no cover - a misdirected import
                raise SystemExit(f"{name}: the renderer was not imported from {root}")
            runs[name][-1][1].pop("source")
            print(f"  run {i + 1} {name}: " + ", ".join(f"{p} {c[p]['cpu']:.1f} s cpu ({c[p]['wall']:.1f} wall, "
                                                         f"{c[p]['compiled']} numba compiles)" for p in presets)
                  + f"; load {os.getloadavg()[0]:.2f}", flush=True)
    table = {name: summary(r, presets) for name, r in runs.items()}
    print(f"\nfirst use with an empty cache, medians of {args.runs} (seconds; cpu = process time):")
    names = list(trees)
    print(f"  {'':28s}" + "".join(f"{n:>14s}" for n in names))
    for key in table[names[0]]:
        print(f"  {key:28s}" + "".join(f"{table[n][key]:14.2f}" for n in names))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--base", type=Path, default=None, help="another tree to measure alternately (e.g. /work/base)")
    ap.add_argument("--runs", type=int, default=3, help="cold-cache processes per tree (medians are printed)")
    ap.add_argument("--presets", default="paper,realistic,hard", help="presets, in the order they are drawn")
    ap.add_argument("--command-only", action="store_true", help="measure only the warm command (the second part)")
    args = ap.parse_args()
    presets = args.presets.split(",")
    trees = {"this tree": ROOT} | ({"base": args.base.resolve()} if args.base else {})
    sys.path.insert(0, str(ROOT))
    from percopt_cli.core.machine import cpu_model

    ncores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    print(f"CPU: {cpu_model()}, {ncores} cores; load average at the start: {os.getloadavg()[0]:.2f}")
    if not args.command_only:
        presets_part(args, trees, presets)
    print(f"\n`python -m percopt_cli.imaging.warm` ({ncores} cores), empty cache, whole command "
          "(CPU includes any worker processes):")
    cmd: dict[str, list[dict]] = {k: [] for k in trees}
    for i in range(args.runs):
        for name, root in (reversed(trees.items()) if i % 2 else trees.items()):
            cmd[name].append(command(root, ncores))
            r = cmd[name][-1]
            print(f"  run {i + 1} {name}: {r['wall']:.1f} s wall, {r['cpu']:.1f} s cpu; load {os.getloadavg()[0]:.2f}",
                  flush=True)
    for name, rs in cmd.items():
        print(f"  {name}: median {statistics.median(r['wall'] for r in rs):.1f} s wall, "
              f"{statistics.median(r['cpu'] for r in rs):.1f} s cpu ({rs[-1]['said']})")
    print(f"load average at the end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()

"""bench_sweep: the same sweep sequentially, on the local process pool and on a Dask LocalCluster.

    .venv/bin/python benchmarks/bench_sweep.py [--points 64] [--episodes 100] [--horizon 100]
                                               [--workers N] [--no-dask]

Each point is an exact-perception closed loop of ``episodes`` episodes on the default
scene (``controller.eta`` varies so that every point is distinct). Prints the wall time
of each executor, the speed-up of the pool over the sequential loop (ideally close to
the number of cores), the Dask overhead per point against the pool (the cluster's start
is timed apart), the load average seen, and checks that the three results.csv are
byte-identical.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from percopt_cli.runs import sweep  # noqa: E402


def make_plan(tmp: Path, points: int, episodes: int, horizon: int) -> sweep.SweepPlan:
    spec = tmp / "bench.yaml"
    spec.write_text(
        f"name: bench\nbase: {ROOT / 'configs' / 'roundabout.yaml'}\n"
        f"set: {{simulation.horizon: {horizon}, perception.kind: exact}}\n"
        f"axes:\n  controller.eta: {{linspace: [0.05, 0.5, {points}]}}\n"
        f"compute: {{simulate: {{episodes: {episodes}}}, bounds: null}}\n"
    )
    return sweep.load_sweep(spec)


def timed(plan: sweep.SweepPlan, out: Path, spec: sweep.SchedulerSpec) -> tuple[float, float, float, bytes]:
    """(start-up seconds, run seconds, sum of the points' own seconds, results.csv bytes)."""
    t0 = time.perf_counter()
    with sweep.open_executor(spec) as ex:
        t1 = time.perf_counter()
        prep = sweep.prepare_output(plan, out, force=True)
        sweep.run_sweep(plan, prep, ex, figures=False)
        t2 = time.perf_counter()
    busy = sum(r["seconds"] for r in sweep.read_results(out / "results.jsonl"))
    return t1 - t0, t2 - t1, busy, (out / "results.csv").read_bytes()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=64)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--horizon", type=int, default=100, help="samples per episode (default scene: 600)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--no-dask", action="store_true")
    ap.add_argument("--repeat", type=int, default=3,
                    help="interleaved repeats; each repeat's ratios are paired, their medians reported")
    args = ap.parse_args()

    print(f"bench_sweep: {args.points} points x {args.episodes} episodes x {args.horizon} samples, "
          f"exact perception, {args.workers} workers, {os.cpu_count()} cores")
    print(f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        plan = make_plan(tmp, args.points, args.episodes, args.horizon)
        runs = [("sequential", sweep.SchedulerSpec("sequential")),
                ("local pool", sweep.SchedulerSpec("local", args.workers))]
        if not args.no_dask:
            runs.append(("dask LocalCluster", sweep.SchedulerSpec("dask-local", args.workers)))
        results: dict[str, tuple[float, float, float, bytes]] = {}
        csvs = set()
        per_rep: dict[str, list[float]] = {name: [] for name, _ in runs}
        for rep in range(args.repeat):
            # Alternate the order of the parallel executors between repeats: whichever runs
            # last in a repeat was measured slower, whatever it was.
            order = runs if rep % 2 == 0 else [runs[0]] + runs[1:][::-1]
            for name, spec in order:
                start, run, busy, csv = timed(plan, tmp / name.replace(" ", "_"), spec)
                csvs.add(csv)
                print(f"  [{rep}] {name:18s} start {start:6.2f} s   run {run:8.2f} s   "
                      f"{run / args.points * 1e3:8.1f} ms/point   points' own time {busy:8.2f} s   "
                      f"load {os.getloadavg()[0]:.2f}")
                per_rep[name].append(run)
                if name not in results or run < results[name][1]:
                    results[name] = (start, run, busy, csv)
        seq, pool = results["sequential"][1], results["local pool"][1]
        print(f"best of {args.repeat}: sequential {seq:.2f} s, local pool {pool:.2f} s")
        print(f"local pool vs sequential: {seq / pool:.2f}x faster ({args.workers} workers, "
              f"{os.cpu_count()} cores)")
        if "dask LocalCluster" in results:
            dask = results["dask LocalCluster"][1]
            over = (dask - pool) / pool * 100
            print(f"dask LocalCluster vs local pool: {dask / pool:.3f}x the time, overhead per point "
                  f"{(dask - pool) / args.points * 1e3:+.1f} ms ({over:+.1f}%; target < 10%), "
                  f"cluster start {results['dask LocalCluster'][0]:.2f} s (not counted)")
            idle = {}
            for name in ("local pool", "dask LocalCluster"):
                _, run, busy, _ = results[name]
                idle[name] = (run * args.workers - busy) / args.points * 1e3
                print(f"  {name}: workers idle {idle[name]:+.1f} ms per point "
                      f"(run x workers - the points' own seconds)")
            per_point = results["local pool"][2] / args.points * 1e3
            extra = idle["dask LocalCluster"] - idle["local pool"]
            print(f"dask scheduling overhead beyond the pool's: {extra:+.1f} ms per point = "
                  f"{extra / per_point * 100:+.1f}% of a point's {per_point:.0f} ms (target < 10%; "
                  "robust to the machine's load, unlike the wall-clock ratio)")
        # Ratios of runs taken side by side in the same repeat, then their median: robust to
        # load that changes between repeats, which the best-of figures above are not.
        ratios = [s / p for s, p in zip(per_rep["sequential"], per_rep["local pool"])]
        print(f"median over {args.repeat} paired repeats: local pool vs sequential "
              f"{statistics.median(ratios):.2f}x faster (each: {', '.join(f'{r:.2f}' for r in ratios)})")
        if "dask LocalCluster" in per_rep:
            over = [(d - p) / p * 100 for d, p in zip(per_rep["dask LocalCluster"], per_rep["local pool"])]
            print(f"median over {args.repeat} paired repeats: dask LocalCluster overhead vs the pool "
                  f"{statistics.median(over):+.1f}% per point (each: {', '.join(f'{o:+.1f}%' for o in over)}; "
                  "target < 10%)")
        same = len(csvs) == 1
        print(f"results.csv identical across executors: {same}")
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    if not same:
        sys.exit(1)


if __name__ == "__main__":
    main()

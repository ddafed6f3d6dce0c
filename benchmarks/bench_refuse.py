"""How fast each writer refuses a job that cannot fit, before any output exists.

For each command, the job of docs/reliability.md (the largest this machine refuses up
front) is run as a fresh ``percopt`` process, ``--repeat`` times, interleaved with the
baseline: ``percopt config show`` of the same config, the floor of any command (the
interpreter, the imports and the config's validation). Each refusal must exit 2 with
``error:`` lines only and leave its directory empty. Prints the median wall times, the
ratio to the baseline, the load average and the CPU.

    python benchmarks/bench_refuse.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from percopt_cli.core.machine import cpu_model  # noqa: E402

CONFIG = ROOT / "configs" / "roundabout.yaml"
PAPER = ROOT / "configs" / "paper.yaml"



def percopt(*args) -> tuple[float, subprocess.CompletedProcess]:
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "percopt_cli", *map(str, args)], capture_output=True, text=True)
    return time.perf_counter() - t0, res


def jobs(work: Path, data: Path | None) -> dict[str, list]:
    sweep = work / "big.yaml"
    sweep.write_text(f"base: {CONFIG}\nset: {{simulation.horizon: 1000000}}\naxes:\n  controller.eta: [0.1, 0.2]\n"
                     "compute:\n  simulate: {episodes: 100000}\n")
    out = {
        "simulate": ["simulate", CONFIG, "--out", work / "o", "--episodes", "100000", "--set",
                     "simulation.horizon=1000000"],
        "gen-data": ["gen-data", CONFIG, "--out", work / "o", "--n", "1000000000"],
        "sweep": ["sweep", sweep, "--out", work / "o", "--scheduler", "sequential"],
    }
    if data is not None:
        out["train"] = ["train", PAPER, "--data", data, "--out", work / "o", "--epochs", "1", "--set",
                        "model.preset=custom", "--set", "model.width=512", "--set", "model.depth=[8, 8, 8]",
                        "--set", "model.stem_stride=1", "--set", "train.batch_size=300",
                        "--set", "train.delta=0.1"]  # a calibration level the small dataset holds
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-train", action="store_true", help="skip train (it needs a 300-image dataset, made here)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        data = None
        if not args.no_train:
            data = work / "data"
            _, res = percopt("gen-data", PAPER, "--out", data, "--n", "300", "--workers", "1")
            assert res.returncode == 0, res.stderr
        times: dict[str, list[float]] = {"baseline (config show)": []}
        lines: dict[str, str] = {}
        todo = jobs(work, data)
        for _ in range(args.repeat):
            t, res = percopt("config", "show", CONFIG)
            assert res.returncode == 0
            times["baseline (config show)"].append(t)
            for name, argv in todo.items():
                t, res = percopt(*argv)
                errs = [ln for ln in res.stderr.splitlines() if ln.strip()]
                assert res.returncode == 2 and errs and all(ln.startswith("error: ") for ln in errs), res.stderr
                assert not (work / "o").exists() and not list(work.glob(".o*")), "the refusal left something"
                times.setdefault(name, []).append(t)
                lines[name] = errs[0]
    base = statistics.median(times["baseline (config show)"])
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; load average {os.getloadavg()}")
    print(f"{'command':<24} {'median s':>9} {'x baseline':>11}")
    for name, ts in times.items():
        print(f"{name:<24} {statistics.median(ts):9.2f} {statistics.median(ts) / base:11.2f}")
    for name, line in lines.items():
        print(f"{name}: {line}")
    print(f"load average at the end {os.getloadavg()}")


if __name__ == "__main__":
    main()

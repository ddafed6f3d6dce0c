"""Runs in and out of Python: simulate a shipped config, tabulate it with pandas, write and read run.mcap.

    python examples/runs_in_python.py OUT_DIR      # writes OUT_DIR/run.mcap, layout.json and a copy of a config

The command-line halves: ``percopt config init paper OUT_DIR/configs`` (a shipped config with
its schema, to edit) and ``percopt foxglove-layout OUT_DIR/run.mcap > OUT_DIR/layout.json``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import percopt_cli as pc


def main() -> None:
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "runs-in-python")
    out.mkdir(exist_ok=True)
    small = os.environ.get("PERCOPT_EXAMPLE_SMALL") == "1"
    cfg = pc.load_config("roundabout", [f"simulation.horizon={40 if small else 600}", "simulation.episodes=3",
                                        "perception.kind=noisy", "perception.noise=0.02"])
    run = pc.simulate(cfg)
    print(repr(run))
    df = run.to_pandas()  # one row per loop, episode and sample
    table = df.groupby(["loop", "episode"], observed=True)["r_err"].agg(["mean", "max"])
    print(table.round(4).to_string())
    summary = pc.summarize(run)
    print("faults:", {loop: v["aggregate"]["faults"] for loop, v in summary["loops"].items()})
    path = pc.write_run(run, cfg, out / "run.mcap", force=True)
    back = pc.read_run(path)
    print(f"read back: complete={back.complete}, {back.run.perception.episodes} episodes; "
          f"the config in the log is the one run: {back.config() == cfg}")
    percopt = [sys.executable, "-m", "percopt_cli"]
    subprocess.run(percopt + ["config", "init", "paper", str(out / "configs"), "--force"], check=True)
    print("the copy loads as the shipped one:", pc.load_config(out / "configs" / "paper.yaml") == pc.load_config("paper"))
    layout = subprocess.run(percopt + ["foxglove-layout", str(path)], check=True, capture_output=True, text=True).stdout
    (out / "layout.json").write_text(layout)
    report = pc.bounds(cfg, derive=True, log=run)
    print(f"Theorem 1 (corrected): certified={report.variants['corrected'].certified}")


if __name__ == "__main__":
    main()

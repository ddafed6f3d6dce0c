"""Simulate the default experiment and plot the paper's Fig. 2 and Fig. 3, in ten lines of API.

    python examples/simulate_and_plot.py [OUT_DIR]     # writes trajectory.png and error.png
"""

import os
import sys
from pathlib import Path

import percopt_cli as pc

out = Path(sys.argv[1] if len(sys.argv) > 1 else "example-out")
horizon = 60 if os.environ.get("PERCOPT_EXAMPLE_SMALL") == "1" else 600
cfg = pc.load_config(Path(__file__).resolve().parents[1] / "configs" / "roundabout.yaml",
                     overrides=["simulation.episodes=4", f"simulation.horizon={horizon}"])
run = pc.simulate(cfg)                                    # both loops: with perception and perfect state
out.mkdir(exist_ok=True)
pc.save_figure(pc.trajectory_figure(run, cfg), out / "trajectory.png")
pc.save_figure(pc.error_figure(run), out / "error.png")
print(f"final |r - r*| = {run.perception.r_err[:, -1].max():.2e} m; wrote {out}/trajectory.png, error.png")

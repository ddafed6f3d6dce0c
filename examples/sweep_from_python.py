"""A parameter study from Python: tracking error and Theorem 1's verdict over the step size eta.

The sweep file is written from a dict here (any YAML file of configs/sweeps/ works the same);
``pc.sweep`` runs it as ``percopt sweep`` does and the rows are read back from results.csv.

    python examples/sweep_from_python.py [OUT_DIR]
"""

import csv
import os
import sys
import tempfile
from pathlib import Path

import yaml

import percopt_cli as pc

small = os.environ.get("PERCOPT_EXAMPLE_SMALL") == "1"
out = Path(sys.argv[1] if len(sys.argv) > 1 else "example-sweep")
spec = {
    "name": "eta",
    "base": str(Path(__file__).resolve().parents[1] / "configs" / "roundabout.yaml"),
    "axes": {"controller.eta": [0.02, 0.05, 0.1] if small else [0.01, 0.02, 0.05, 0.1, 0.2],
             "simulation.horizon": [60 if small else 600]},
    "mode": "grid",
    "compute": {"simulate": {"episodes": 2}, "bounds": {"derive": True}},
}
with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False) as f:
    yaml.safe_dump(spec, f)
outcome = pc.sweep(f.name, out, scheduler="sequential")
os.unlink(f.name)
with open(out / "results.csv", newline="") as fh:
    for row in csv.DictReader(fh):
        print(f"eta = {row['controller.eta']:>5}: final |z| {float(row['z_final_mean']):.2e}, "
              f"corrected certified: {row['certified_corrected']}")
print(f"{outcome.points} points in {outcome.seconds:.1f} s; wrote {out}/results.csv")

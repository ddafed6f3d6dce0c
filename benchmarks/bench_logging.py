"""Speed of writing and reading run.mcap (not a test).

Runs the closed loop once (``perception: exact``, default scene) and logs it twice in one
process: a naive baseline (one JSON record of lists per episode, sample and loop, every
episode, the obvious way) and ``percopt_cli.io.runlog.write_run`` (Foxglove topics for
``simulation.log_episodes`` episodes plus one packed record per sample for all of them).
Prints sample-steps/s (episodes x samples per second), the ratio, file sizes, the read
time and the load average.

    .venv/bin/python benchmarks/bench_logging.py [EPISODES] [HORIZON]   (defaults: 100 600)
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

from mcap.writer import Writer

from percopt_cli.core.config import load_config
from percopt_cli.io.runlog import read_run, write_run
from percopt_cli.runs.experiment import make_estimator
from percopt_cli.runs.simulate import run_experiment


def naive(path: Path, run) -> None:
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("record", "jsonschema", b'{"type":"object"}')
        channels = {}
        for label, tr in (("perception", run.perception), ("oracle", run.oracle)):
            for e in range(tr.episodes):
                channels[label, e] = w.register_channel(f"/{label}/episode_{e}", "json", sid)
        for k in range(run.perception.samples):
            for label, tr in (("perception", run.perception), ("oracle", run.oracle)):
                ns = int(tr.t[k] * 1e9)
                for e in range(tr.episodes):
                    rec = {"k": k, "x": tr.x[e, k].tolist(), "x_hat": tr.x_hat[e, k].tolist(),
                           "u": tr.u[e, k].tolist(), "u_star": tr.u_star[e, k].tolist(),
                           "x_star": tr.x_star[e, k].tolist(), "r_star": tr.r_star[e, k].tolist(),
                           "z_norm": float(tr.z_norm[e, k]), "r_err": float(tr.r_err[e, k]),
                           "waypoint": int(tr.waypoint[e, k]), "fault": bool(tr.fault[e, k]),
                           "clearance": tr.clearance[e, k].tolist(), "alive": bool(tr.alive[e, k])}
                    w.add_message(channels[label, e], ns, json.dumps(rec).encode(), ns)
        w.finish()


def main() -> None:
    episodes = int(sys.argv[1]) if len(sys.argv) > 1 else 100
    horizon = int(sys.argv[2]) if len(sys.argv) > 2 else 600
    cfg = load_config(Path(__file__).parents[1] / "configs" / "roundabout.yaml",
                      [f"simulation.horizon={horizon}", f"simulation.episodes={episodes}"])
    t0 = time.perf_counter()
    run = run_experiment(cfg, make_estimator(cfg), keep_images=min(cfg.simulation.log_episodes, episodes))
    t_sim = time.perf_counter() - t0
    steps = run.perception.episodes * run.perception.samples
    with tempfile.TemporaryDirectory() as tmp:
        base, ours = Path(tmp) / "naive.mcap", Path(tmp) / "run.mcap"
        t0 = time.perf_counter()
        naive(base, run)
        t_naive = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_run(ours, run, cfg)
        t_ours = time.perf_counter() - t0
        t0 = time.perf_counter()
        read_run(ours)
        t_read = time.perf_counter() - t0
        size_b, size_o = base.stat().st_size, ours.stat().st_size
    print(f"episodes={episodes} samples={run.perception.samples} (both loops logged); simulation took {t_sim:.2f} s")
    print(f"naive JSON per episode (no images, no Foxglove topics): {t_naive:.2f} s, "
          f"{steps / t_naive:,.0f} sample-steps/s, {size_b / 1e6:.1f} MB")
    print(f"percopt write_run ({cfg.simulation.log_episodes} episodes in full, images): {t_ours:.2f} s, "
          f"{steps / t_ours:,.0f} sample-steps/s, {size_o / 1e6:.1f} MB; ratio {t_naive / t_ours:.1f}x")
    print(f"percopt read_run: {t_read:.2f} s; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()

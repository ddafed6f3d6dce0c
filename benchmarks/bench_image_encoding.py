"""Size and write time of run.mcap per ``simulation.image_encoding`` (raw, png, jpeg), on one run.

    python benchmarks/bench_image_encoding.py [--episodes 3] [--config roundabout]

Simulates the config once (its ``log_episodes`` episodes keep their camera images), then
writes the same run with each encoding (``--repeat`` rounds, interleaved, the median time)
and prints the file sizes, the camera topics' share and the write times, with the CPU and
the load average.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import percopt_cli as pc  # noqa: E402
from percopt_cli.core.machine import cpu_model  # noqa: E402
from percopt_cli.io.runlog import write_run  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--config", default="roundabout")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print(f"CPU: {cpu_model()}, load before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    cfg = pc.load_config(args.config, [f"simulation.episodes={args.episodes}"])
    keep = min(cfg.simulation.log_episodes or args.episodes, args.episodes)
    run = pc.simulate(cfg, keep_images=keep)
    times: dict[str, list[float]] = {}
    sizes: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeat):
            for enc in ("raw", "png", "jpeg"):
                c = cfg.model_copy(update={"simulation": replace_sim(cfg, enc)})
                path = Path(tmp) / f"{enc}.mcap"
                t0 = time.perf_counter()
                write_run(path, run, c)
                times.setdefault(enc, []).append(time.perf_counter() - t0)
                sizes[enc] = path.stat().st_size
    images = run.perception.images
    print(f"{args.config}: {args.episodes} episodes x {run.perception.samples} samples, {keep} with images "
          f"{list(images.shape[2:]) if images is not None else None}")
    for enc in ("raw", "png", "jpeg"):
        print(f"  {enc:5s} {sizes[enc] / 1e6:8.2f} MB   write {statistics.median(times[enc]):6.3f} s")
    print(f"load after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


def replace_sim(cfg, enc: str):
    return cfg.simulation.model_copy(update={"image_encoding": enc})



if __name__ == "__main__":
    main()

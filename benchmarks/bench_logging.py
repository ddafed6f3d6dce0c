"""Speed of writing and reading run.mcap, and its share of a `percopt simulate` (not a test).

Runs what `percopt simulate` runs (``perception: exact``, default scene): the two loops,
the summary, the log and the figures, and logs the same run three ways in one process,
in turn (``--repeat`` rounds, medians):

* ``format 1``: ``/episodes`` before protobuf -- one JSON record per sample whose arrays
  are base64 strings, in zstd chunks of 256 KiB as format 1 wrote them (the per-episode
  topics of format 2; no ``/poses``);
* ``protobuf library``: ``percopt.Batch`` filled with ``msg.x.extend(array)`` and
  serialized by protobuf (plus ``/poses`` through protobuf's classes);
* ``percopt write_run``: ``percopt.Batch`` and ``/poses`` packed from numpy (percopt_cli.io.records).

Prints wall and CPU seconds, sample-steps per CPU second, file sizes, read times, the
log's share of the command (target: at most 20 %; the command is loops + summary +
figures + log, as `percopt simulate` runs them), the CPU and the load average.

    .venv/bin/python benchmarks/bench_logging.py [EPISODES] [HORIZON] [--repeat R] [--library]
    (defaults: 1000 600 1; --library adds the protobuf-library writer, which is slow)
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

from percopt_cli.core.config import load_config
from percopt_cli.core.machine import cpu_model
from percopt_cli.io import runlog
from percopt_cli.io.records import BATCH, message_class
from percopt_cli.io.runformat import V1_BATCH_FIELDS, stamp
from percopt_cli.io.runlog import read_run, write_run
from percopt_cli.runs.experiment import Experiment
from percopt_cli.runs.report import summarize, write_figures
from percopt_cli.runs.simulate import run_experiment


class FormatOneWriter(runlog.RunWriter):
    """``/episodes`` as format 1 wrote it: JSON with base64 arrays, zstd chunks of 256 KiB; no ``/poses``."""

    def __init__(self, *args, **kwargs):
        kwargs.update(compression="zstd", chunk_size=1 << 18)
        super().__init__(*args, **kwargs)

    def _write_batch(self, label, ns, values):
        record = {"k": values["k"], "t": values["t"], "lambda_k": values["lambda_k"], "episodes": values["episodes"]}
        for name, (code, _) in V1_BATCH_FIELDS.items():
            record[name] = base64.b64encode(np.ascontiguousarray(values[name], dtype=code).tobytes()).decode("ascii")
        ch = self._channel(runlog.topic(label, None, "episodes"), "percopt.Metrics")  # any JSON schema id
        self._writer.add_message(channel_id=ch, log_time=ns, publish_time=ns,
                                 data=json.dumps(record, separators=(",", ":")).encode())

    def _write_poses(self, label, ns, r, theta):
        pass


class LibraryWriter(runlog.RunWriter):
    """``percopt.Batch`` and ``/poses`` built with protobuf's generated classes."""

    def _write_batch(self, label, ns, values):
        msg = message_class(BATCH)()
        for name, v in values.items():
            if v is None:
                continue
            if np.ndim(v):
                getattr(msg, name).extend(np.asarray(v).ravel().tolist())
            else:
                setattr(msg, name, v)
        self._raw(runlog.topic(label, None, "episodes"), type(msg), msg.SerializeToString(), ns)

    def _write_poses(self, label, ns, r, theta):
        poses = [Pose(position=Vector3(x=float(a), y=float(b), z=0.0),
                      orientation=Quaternion(x=0.0, y=0.0, z=float(np.sin(th / 2)), w=float(np.cos(th / 2))))
                 for (a, b), th in zip(np.nan_to_num(r), np.nan_to_num(theta), strict=True)]
        self._proto(runlog.topic(label, None, "poses"), PosesInFrame(timestamp=stamp(ns), frame_id="map", poses=poses),
                    ns)


class Clock:
    """Wall and CPU seconds of a block (``with Clock() as c: ...; c.wall, c.cpu``): on a shared
    machine the CPU time of this single-threaded work is the steadier figure."""

    def __enter__(self) -> "Clock":
        self._w, self._c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc) -> None:
        self.wall, self.cpu = time.perf_counter() - self._w, time.process_time() - self._c


def _log(writer_cls, path: Path, run, cfg) -> Clock:
    saved = runlog.RunWriter
    runlog.RunWriter = writer_cls
    try:
        with Clock() as c:
            write_run(path, run, cfg)
        return c
    finally:
        runlog.RunWriter = saved



def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("episodes", nargs="?", type=int, default=1000)
    ap.add_argument("horizon", nargs="?", type=int, default=600)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--library", action="store_true", help="also time the protobuf-library writer (slow)")
    args = ap.parse_args()
    cfg = load_config(Path(__file__).parents[1] / "configs" / "roundabout.yaml",
                      [f"simulation.horizon={args.horizon}", f"simulation.episodes={args.episodes}",
                       "perception.kind=exact"])
    with Clock() as sim:
        exp = Experiment.from_config(cfg)
        keep = min(cfg.simulation.log_episodes or args.episodes, args.episodes) if cfg.simulation.log_images else 0
        run = run_experiment(exp, keep_images=keep)
    steps = run.perception.episodes * run.perception.samples
    writers = {"format 1 (JSON, base64)": FormatOneWriter, "protobuf library": LibraryWriter,
               "percopt write_run": runlog.RunWriter}
    if not args.library:
        del writers["protobuf library"]
    times: dict[str, list[Clock]] = {name: [] for name in writers}
    reads: dict[str, list[float]] = {name: [] for name in writers}
    sizes: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as tmp:
        with Clock() as summ:
            summary = summarize(run)
        with Clock() as fig:
            write_figures(run, exp, Path(tmp))
        for _ in range(args.repeat):
            for i, (name, cls) in enumerate(writers.items()):  # interleaved: A, B, C, A, B, C, ...
                path = Path(tmp) / f"run{i}.mcap"
                times[name].append(_log(cls, path, run, cfg))
                sizes[name] = path.stat().st_size
                with Clock() as rd:
                    read_run(path)
                reads[name].append(rd.cpu)
                path.unlink()
    assert summary["episodes"] == args.episodes
    print(f"episodes={args.episodes} samples={run.perception.samples} (both loops logged, "
          f"{cfg.simulation.log_episodes} in full with images); wall (CPU) seconds: loops {sim.wall:.2f} "
          f"({sim.cpu:.2f}), summary {summ.wall:.2f} ({summ.cpu:.2f}), figures {fig.wall:.2f} ({fig.cpu:.2f})")
    for name in writers:
        wall = statistics.median(c.wall for c in times[name])
        cpu = statistics.median(c.cpu for c in times[name])
        share_w = wall / (sim.wall + summ.wall + fig.wall + wall)
        share_c = cpu / (sim.cpu + summ.cpu + fig.cpu + cpu)
        print(f"{name:>24}: write {wall:6.2f} s wall, {cpu:6.2f} s CPU ({steps / cpu:9,.0f} sample-steps per CPU s), "
              f"{sizes[name] / 1e6:6.1f} MB, read {statistics.median(reads[name]):5.2f} s CPU; "
              f"log share of the command: {100 * share_w:4.1f} % wall, {100 * share_c:4.1f} % CPU")
    base = statistics.median(c.cpu for c in times["format 1 (JSON, base64)"])
    ours = statistics.median(c.cpu for c in times["percopt write_run"])
    print(f"write_run vs format 1 (CPU): {base / ours:.2f}x; {cpu_model()}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()

"""kill -9 each writer at seeded random moments: no output ever looks complete, and the rerun works.

For every writer (gen-data, train, simulate, sweep, report) a subprocess is started and
killed (SIGKILL: no cleanup runs) at a moment drawn from a seeded generator, measured
from when it holds its output's lock (past imports and config checks). After each kill
the output is either absent or complete and valid (a kill that lands after the final
rename); afterwards a rerun without --force works (sweep: --resume), the lock files and
the killed writers' partial directories are gone, ``train --resume`` and ``sweep --resume``
keep every finished epoch or point, and ``report --salvage`` reads the valid part of a
killed simulate's log. The counts are kept in ``KILLS`` and printed with ``-s`` for
docs/reliability.md. Every test here kills subprocesses: all are ``slow``.
"""

from __future__ import annotations

import json
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from percopt_cli.core.atomic import PARTIAL_TAG, lock_path

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "roundabout.yaml"
PAPER = ROOT / "configs" / "paper.yaml"
SEED = 16
KILLS_PER_COMMAND = 5
KILLS: dict[str, dict[str, int]] = {}

pytestmark = pytest.mark.slow


def spawn(args: list, cwd: Path) -> subprocess.Popen:
    log = open(cwd / f".log-{time.monotonic_ns()}", "w")  # noqa: SIM115 - closed with the process
    p = subprocess.Popen([sys.executable, "-m", "percopt_cli", *map(str, args)], cwd=cwd, stdout=log,
                         stderr=subprocess.STDOUT)
    p.log = log  # type: ignore[attr-defined]
    return p


def kill_after(p: subprocess.Popen, ready, delay: float, limit: float = 300) -> tuple[bool, float]:
    """Wait until ``ready()`` (or the process ends), then ``delay`` s, then SIGKILL.

    Returns (the kill landed: the process was still running, seconds from ready to the end)."""
    deadline = time.monotonic() + limit
    while p.poll() is None and not ready():
        assert time.monotonic() < deadline, "the writer never got ready"
        time.sleep(0.01)
    t0 = time.monotonic()
    while p.poll() is None and time.monotonic() < t0 + delay:
        time.sleep(0.005)
    alive = p.poll() is None
    if alive:
        p.kill()
    p.wait()
    p.log.close()  # type: ignore[attr-defined]
    return alive, time.monotonic() - t0


class KillPoints:
    """Seeded kill moments for one command: a fraction ``u`` (uniform, seeded) of a span that
    starts as a guess and becomes 0.8 x the ready-to-exit time of a run that finished before
    its kill, so the kills land inside the work on a fast or a slow machine."""

    def __init__(self, command: str, span: float) -> None:
        self.command = command
        self.span = span
        self.rng = random.Random(f"{SEED}-{command}")

    def kill(self, p: subprocess.Popen, ready) -> bool:
        landed, took = kill_after(p, ready, self.rng.random() * self.span)
        if not landed:
            self.span = 0.8 * took
        return landed


def run(args: list, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "percopt_cli", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True)


def count(command: str, killed: bool, looked_complete_but_was_not: bool) -> None:
    k = KILLS.setdefault(command, {"tried": 0, "killed": 0, "false_complete": 0})
    k["tried"] += 1
    k["killed"] += int(killed)
    k["false_complete"] += int(looked_complete_but_was_not)


def counted(command: str) -> dict[str, int]:
    """The command's counts, printed for docs/reliability.md (``pytest -s``); each test asserts on its own."""
    k = KILLS[command]
    print(f"\nkill -9 {command}: {k}")
    return k


def names(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir() if not p.name.startswith(".log-"))


def png_ok(path: Path) -> bool:
    data = path.read_bytes()
    return data.startswith(b"\x89PNG\r\n\x1a\n") and data.endswith(b"IEND\xaeB`\x82")


# ------------------------------------------------------------------ gen-data


def dataset_ok(d: Path) -> bool:
    from percopt_cli.core.errors import PercoptError
    from percopt_cli.io.dataset import verify_dataset

    try:
        verify_dataset(d)
    except PercoptError:
        return False
    return True


def test_gen_data_killed_anywhere(tmp_path):
    out = tmp_path / "D"
    args = ["gen-data", PAPER, "--out", out, "--n", "2000", "--workers", "1", "--threads", "1",
            "--set", "dataset.shard_size=400", "--set", "dataset.chunk_size=200"]
    points = KillPoints("gen-data", 1.0)
    for _ in range(KILLS_PER_COMMAND):
        killed = points.kill(spawn(args, tmp_path), lambda: lock_path(out).exists())
        count("gen-data", killed, out.exists() and not dataset_ok(out))
        if out.exists():  # it finished before the kill: start again
            shutil.rmtree(out)
    res = run(args, tmp_path)
    assert res.returncode == 0, res.stderr
    assert dataset_ok(out) and names(tmp_path) == ["D"]
    assert counted("gen-data")["false_complete"] == 0


# ------------------------------------------------------------------ simulate and report --salvage


SIM = ["simulate", CONFIG, "--threads", "1", "--episodes", "8", "--set", "simulation.horizon=150",
       "--set", "simulation.log_episodes=8"]


def run_ok(d: Path) -> bool:
    from percopt_cli.core.errors import PercoptError
    from percopt_cli.io.runlog import read_run

    shown = {p.name for p in d.iterdir() if PARTIAL_TAG not in p.name}  # a partial file does not look complete
    if shown != {"run.mcap", "summary.json", "trajectory.png", "error.png"}:
        return False
    try:
        log = read_run(d / "run.mcap")
        json.loads((d / "summary.json").read_text())
    except (PercoptError, ValueError):
        return False
    return log.complete and png_ok(d / "trajectory.png") and png_ok(d / "error.png")


def test_simulate_killed_anywhere_and_report_salvages_the_log(tmp_path):
    out = tmp_path / "run"
    args = [*SIM, "--out", out]
    def half_written_log() -> bool:
        logs = list(tmp_path.glob(f".run{PARTIAL_TAG}*/.run.mcap{PARTIAL_TAG}*"))
        return bool(logs) and logs[0].stat().st_size > 1_000_000  # past the first chunk (0.9 MB of 16 MB): one whole chunk on disk

    # one kill while the log is half written: its valid part is read back below
    landed, _ = kill_after(spawn(args, tmp_path), half_written_log, 0.0)
    count("simulate", landed, out.exists() and not run_ok(out))
    assert landed and not out.exists()
    (partial,) = tmp_path.glob(f".run{PARTIAL_TAG}*")
    salvageable = tmp_path / "salvaged"
    partial.rename(salvageable)  # kept aside: the next writer removes a dead writer's partial
    points = KillPoints("simulate", 2.0)
    for _ in range(KILLS_PER_COMMAND - 1):
        killed = points.kill(spawn(args, tmp_path), lambda: lock_path(out).exists())
        count("simulate", killed, out.exists() and not run_ok(out))
        if out.exists():
            shutil.rmtree(out)
    res = run(args, tmp_path)
    assert res.returncode == 0, res.stderr
    assert run_ok(out) and names(tmp_path) == ["run", "salvaged"]
    assert counted("simulate")["false_complete"] == 0
    # report --salvage: the killed writer's log (no run.mcap, its .run.mcap.partial-*) is read
    refused = run(["report", salvageable], tmp_path)
    assert refused.returncode == 2
    got = run(["report", salvageable, "--salvage", "--out", tmp_path / "rep"], tmp_path)
    assert got.returncode in (0, 1), got.stderr
    assert "has no run.mcap; reading the log a killed simulate left" in got.stderr
    summary = json.loads((tmp_path / "rep" / "summary.json").read_text())
    s = summary["salvaged"]
    assert 0 < s["samples_read"] < s["samples_total"] == 151
    assert png_ok(tmp_path / "rep" / "trajectory.png")
    # what it read is what the full run wrote, sample for sample
    from percopt_cli.io.runlog import read_run

    full = read_run(out / "run.mcap").run.perception
    part = read_run(next(salvageable.glob(f".run.mcap{PARTIAL_TAG}*")), salvage=True).run.perception
    k = part.samples
    np.testing.assert_array_equal(part.x, full.x[:, :k])
    np.testing.assert_array_equal(part.z_norm, full.z_norm[:, :k])


def test_report_killed_anywhere_leaves_old_or_whole_files(tmp_path):
    out = tmp_path / "run"
    assert run([*SIM, "--out", out], tmp_path).returncode == 0
    before = (out / "summary.json").read_bytes()
    points = KillPoints("report", 1.0)
    for _ in range(KILLS_PER_COMMAND):
        killed = points.kill(spawn(["report", out, "--force"], tmp_path), lambda: lock_path(out).exists())
        ok = run_ok(out)  # every file whole (old or new): the partial files are hidden names
        count("report", killed, not ok)
        assert ok
    res = run(["report", out, "--force"], tmp_path)
    assert res.returncode == 0, res.stderr
    assert (out / "summary.json").read_bytes() != b"" and run_ok(out)
    assert sorted(p.name for p in out.iterdir()) == ["error.png", "run.mcap", "summary.json", "trajectory.png"]
    assert names(tmp_path) == ["run"]
    assert json.loads(before)["loops"].keys() == json.loads((out / "summary.json").read_text())["loops"].keys()
    assert counted("report")["false_complete"] == 0


# ------------------------------------------------------------------ train --resume


def model_ok(d: Path) -> bool:
    from percopt_cli.core.errors import PercoptError
    from percopt_cli.perception.model import load_model_dir

    try:
        load_model_dir(d)
    except PercoptError:
        return False
    return (d / "train.mcap").is_file()


def test_train_killed_anywhere_and_resume_keeps_the_finished_epochs(tiny_dataset, tmp_path):
    import torch

    out = tmp_path / "M"
    args = ["train", PAPER, "--data", tiny_dataset, "--out", out, "--epochs", "6", "--quiet", "--threads", "1",
            "--set", "model.preset=tiny", "--set", "train.batch_size=16", "--set", "train.delta=0.1"]

    def checkpoints():
        return [p / "checkpoint.pt" for p in tmp_path.glob(f".M{PARTIAL_TAG}*") if (p / "checkpoint.pt").exists()]

    points = KillPoints("train", 2.0)
    for i in range(KILLS_PER_COMMAND):
        ready = (lambda: bool(checkpoints())) if i % 2 else (lambda: lock_path(out).exists())
        killed = points.kill(spawn(args, tmp_path), ready)
        count("train", killed, out.exists() and not model_ok(out))
        if out.exists():
            shutil.rmtree(out)
    if not checkpoints():  # a later run finished (and removed the killed runs' checkpoints): one kill more,
        killed, _ = kill_after(spawn(args, tmp_path), lambda: bool(checkpoints()), 0.0)  # at the first one
        count("train", killed, out.exists() and not model_ok(out))
    cks = checkpoints()
    assert cks, "no kill left a checkpoint"
    newest = max(cks, key=lambda p: p.stat().st_mtime)
    ck = torch.load(newest, weights_only=True)
    finished = int(ck["epoch"])
    kept = json.loads(ck["history"])
    res = run([*args, "--resume"], tmp_path)
    assert res.returncode == 0, res.stderr
    assert "resumed" in res.stdout
    assert names(tmp_path) == ["M"]  # the other checkpoints went with the finished run
    # every epoch finished before the kill is in the final curves, as it was
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    with open(out / "train.mcap", "rb") as fh:
        val = [m for _, ch, _, m in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages()
               if ch.topic == "/val/error"]
    assert len(val) == 6 and finished == len(kept["val"])
    for rec, msg in zip(kept["val"], val):  # protobuf doubles hold the checkpoint's numbers exactly
        assert {k: getattr(msg, k) for k in rec} == rec
    assert counted("train")["false_complete"] == 0


# ------------------------------------------------------------------ sweep --resume


def test_sweep_killed_anywhere_and_resume_keeps_the_finished_points(tmp_path):
    spec = tmp_path / "s.yaml"
    spec.write_text(f"base: {CONFIG}\nset: {{simulation.horizon: 40}}\naxes:\n"
                    "  controller.eta: {linspace: [0.05, 0.5, 4]}\n  seed: {range: 3}\n"
                    "compute:\n  simulate: {episodes: 2}\n")
    out = tmp_path / "S"
    args = ["sweep", spec, "--out", out, "--scheduler", "sequential", "--no-figures"]
    work = tmp_path / ".S.partial-sweep"
    kept_rows: dict[str, str] = {}
    points = KillPoints("sweep", 3.0)
    for i in range(KILLS_PER_COMMAND):
        a = args + (["--resume"] if i else [])
        killed = points.kill(spawn(a, tmp_path), lambda: lock_path(out).exists())
        looked = out.exists() and not (out / "results.csv").is_file()
        count("sweep", killed, looked)
        if work.exists():
            for line in (work / "results.jsonl").read_text().splitlines(keepends=True):
                if line.endswith("\n"):
                    row = json.loads(line)
                    if row["status"] == "ok":
                        kept_rows.setdefault(row["hash"], line)
        if out.exists():
            break
    res = run([*args, "--resume"], tmp_path)
    assert res.returncode == 0, res.stderr
    got = {json.loads(s)["hash"]: s for s in (out / "results.jsonl").read_text().splitlines(keepends=True)}
    assert len(got) == 12
    for h, line in kept_rows.items():  # each finished point kept byte for byte (its timing included)
        assert got[h] == line
    assert names(tmp_path) == ["S", "s.yaml"]
    assert counted("sweep")["false_complete"] == 0

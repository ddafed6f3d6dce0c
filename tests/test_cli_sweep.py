"""`percopt sweep` end to end with the real point function (tiny horizons, few episodes)."""

from __future__ import annotations

import csv
import io
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from percopt_cli.cli.main import app
from percopt_cli.core.config import load_config
from percopt_cli.runs import sweep
from percopt_cli.runs.experiment import make_estimator
from percopt_cli.runs.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]
BASE = ROOT / "configs" / "roundabout.yaml"
runner = CliRunner()

# A 2 x 2 grid; the network points fail (no --model): a failing point is a row, the rest complete.
GRID = f"""name: tiny
base: {BASE}
set: {{simulation.horizon: 6, simulation.substeps: 1}}
axes:
  controller.eta: [0.1, 0.3]
  perception.kind: [exact, network]
compute:
  simulate: {{episodes: 2}}
  bounds: {{derive: true}}
"""


def cli(*args: str):
    return runner.invoke(app, ["sweep", *args])


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    d = tmp_path_factory.mktemp("grid")
    (d / "tiny.yaml").write_text(GRID)
    return d / "tiny.yaml"


@pytest.fixture(scope="module")
def sequential_run(grid):
    out = grid.parent / "seq"
    res = cli(str(grid), "--out", str(out), "--scheduler", "sequential")
    return res, out


def rows_of(out: Path):
    return list(csv.DictReader(io.StringIO((out / "results.csv").read_text())))


def test_failing_points_are_rows_with_their_error_and_the_rest_complete(sequential_run):
    res, out = sequential_run
    assert res.exit_code == 1, res.output
    assert "4 points (4 computed, 0 kept, 2 failed)" in res.stdout
    assert res.stderr.count("failed: point") == 2
    rows = rows_of(out)
    assert [r["perception.kind"] for r in rows] == ["exact", "network", "exact", "network"]
    for r in rows:
        if r["perception.kind"] == "network":
            assert r["status"] == "error"
            assert r["error"] == "perception.kind is network: pass --model MODEL_DIR"
            assert r["z_tail"] == ""
        else:
            assert r["status"] == "ok" and r["error"] == ""
            assert r["certified_corrected"] in ("true", "false")
            assert float(r["rho_M1_corrected"]) > 0
    assert (out / "stability_map.png").exists()
    assert not sweep.partial_dir(out).exists()


def test_metrics_equal_an_independent_simulate_call(sequential_run):
    _, out = sequential_run
    r = rows_of(out)[2]  # eta = 0.3, exact
    cfg = load_config(BASE, ["simulation.horizon=6", "simulation.substeps=1", "controller.eta=0.3"])
    tr = simulate(cfg, make_estimator(cfg), episodes=2)
    z = tr.z_norm[:, 3:]  # samples k >= K/2 = 3 of k = 0..6
    assert float(r["z_tail"]) == pytest.approx(float(z.mean()), rel=1e-12)
    assert float(r["z_max"]) == pytest.approx(float(tr.z_norm.max()), rel=1e-12)
    assert int(r["episodes"]) == 2


def test_local_pool_and_dask_localcluster_give_exactly_the_sequential_rows(grid, sequential_run):
    _, seq = sequential_run
    ref = (seq / "results.csv").read_bytes()
    pool = grid.parent / "pool"
    res = cli(str(grid), "--out", str(pool), "--scheduler", "local", "--workers", "2")
    assert res.exit_code == 1, res.output
    assert (pool / "results.csv").read_bytes() == ref
    dask = grid.parent / "dask"
    res = cli(str(grid), "--out", str(dask), "--scheduler", "local:2")
    assert res.exit_code == 1, res.output
    assert "Dask LocalCluster with 2 workers" in res.stderr
    assert (dask / "results.csv").read_bytes() == ref
    assert json.loads((dask / "spec.json").read_text())["sweep_hash"] == sweep.load_sweep(grid).sweep_hash


def test_resume_after_a_killed_run_completes_the_missing_points_only(tmp_path):
    spec = tmp_path / "kill.yaml"
    spec.write_text(f"base: {BASE}\nset: {{simulation.horizon: 40, simulation.substeps: 1}}\n"
                    "axes:\n  controller.eta: {linspace: [0.05, 0.5, 10]}\n"
                    "compute: {simulate: {episodes: 2}, bounds: null}\n")
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "percopt_cli", "sweep", str(spec), "--out", str(out),
                             "--scheduler", "sequential", "--no-figures"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    jsonl = sweep.partial_dir(out) / "results.jsonl"
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline:
            if jsonl.exists() and len(jsonl.read_text().splitlines()) >= 3:
                break
            if proc.poll() is not None:
                pytest.fail("the sweep finished before it could be killed")
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(10)
    assert not out.exists()  # nothing complete-looking after a kill
    kept = [json.loads(s) for s in jsonl.read_text().splitlines() if s.endswith("}")]
    assert 3 <= len(kept) < 10
    # the unfinished sweep is not silently restarted
    res = cli(str(spec), "--out", str(out), "--scheduler", "sequential")
    assert res.exit_code == 2 and "pass --resume to continue it" in res.stderr
    res = cli(str(spec), "--out", str(out), "--scheduler", "sequential", "--resume", "--no-figures")
    assert res.exit_code == 0, res.output
    done = len(kept)
    assert f"{done} of 10 points done, {10 - done} to run" in res.stderr
    assert f"10 points ({10 - done} computed, {done} kept, 0 failed)" in res.stdout
    final = [json.loads(s) for s in (out / "results.jsonl").read_text().splitlines()]
    assert sorted(r["index"] for r in final) == list(range(10))
    by_hash = {r["hash"]: r for r in final}
    for r in kept:  # the points done before the kill were kept, not recomputed
        assert by_hash[r["hash"]] == r
    # the resumed CSV equals a clean run's
    ref = tmp_path / "ref"
    res = cli(str(spec), "--out", str(ref), "--scheduler", "sequential", "--no-figures")
    assert res.exit_code == 0, res.output
    assert (out / "results.csv").read_bytes() == (ref / "results.csv").read_bytes()


# ------------------------------------------------------------------ bad input: one line, exit 2


def one_error(res) -> str:
    assert res.exit_code == 2, res.output
    lines = [s for s in res.stderr.splitlines() if s]
    assert all(s.startswith("error: ") for s in lines), res.stderr
    assert "Traceback" not in res.output
    return lines[0][len("error: "):] if len(lines) == 1 else "\n".join(lines)


def test_axis_on_a_missing_config_path(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text(f"base: {BASE}\naxes:\n  controller.etaa: [0.1]\n")
    msg = one_error(cli(str(p), "--out", str(tmp_path / "o")))
    assert msg.startswith(f"{p}:3: axes.controller.etaa: no such config path: 'etaa' is not a key of controller")
    assert not (tmp_path / "o").exists() and not sweep.partial_dir(tmp_path / "o").exists()


def test_invalid_points_are_listed_before_anything_runs(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text(f"base: {BASE}\naxes:\n  simulation.tau: [0.1, 0.0]\n")
    res = cli(str(p), "--out", str(tmp_path / "o"))
    assert res.exit_code == 2
    assert res.stderr.splitlines() == [
        f"error: {p}: point 1 (simulation.tau=0): simulation.tau: must be > 0 (got 0)",
        f"error: {p}: 1 of 2 points make the base config invalid; narrow the axes",
    ]
    assert list(tmp_path.iterdir()) == [p]


def test_unreachable_scheduler_fails_fast_with_a_clear_line(grid, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    msg = one_error(cli(str(grid), "--out", str(tmp_path / "o"), "--scheduler", f"tcp://127.0.0.1:{port}",
                        "--connect-timeout", "1"))
    assert time.monotonic() - t0 < 10
    assert msg.startswith(f"--scheduler tcp://127.0.0.1:{port}: cannot reach a Dask scheduler within 1 s")
    assert not (tmp_path / "o").exists()


def test_output_dir_holding_a_different_sweep(grid, sequential_run, tmp_path):
    _, out = sequential_run
    other = tmp_path / "other.yaml"
    other.write_text(GRID.replace("[0.1, 0.3]", "[0.1, 0.4]"))
    msg = one_error(cli(str(other), "--out", str(out), "--resume"))
    assert msg.startswith(f"{out}: holds a different sweep ('tiny', 4 points")
    msg = one_error(cli(str(other), "--out", str(out)))
    assert msg == f"{out}: output directory already exists; pass --force to replace it"


@pytest.mark.parametrize("args, needle", [
    (["--scheduler", "local:0"], "local:N needs a worker count N >= 1"),
    (["--scheduler", "local:2", "--workers", "3"], "--workers 3: only sizes the local pool"),
    (["--resume", "--force"], "--resume and --force contradict each other"),
])
def test_bad_arguments(grid, tmp_path, args, needle):
    assert needle in one_error(cli(str(grid), "--out", str(tmp_path / "o"), *args))


def test_dry_run_validates_every_point_and_runs_nothing(grid, tmp_path):
    res = cli(str(grid), "--dry-run")
    assert res.exit_code == 0, res.output
    assert res.stdout.strip() == f"{grid}: 4 points over controller.eta, perception.kind (grid); all valid"


def test_shipped_sweep_files_are_valid():
    files = sorted((ROOT / "configs" / "sweeps").glob("*.yaml"))
    assert any(f.name == "tau_eta.yaml" for f in files)
    for f in files:
        plan = sweep.load_sweep(f)
        assert len(plan.points) >= 2


def test_sweep_json_summary_and_the_python_api(grid, sequential_run, tmp_path):
    import json

    import percopt_cli as pc

    res = cli(str(grid), "--out", str(tmp_path / "j"), "--scheduler", "sequential", "--json", "--threads", "1")
    assert res.exit_code == 1  # the network points fail (no --model): rows with their error
    got = json.loads(res.stdout)
    assert (got["points"], got["failed"], got["computed"]) == (4, 2, 4) and got["out"] == str(tmp_path / "j")
    # The API runs the same sweep and writes the same results.csv bytes.
    outcome = pc.sweep(grid, tmp_path / "api", scheduler="sequential")
    assert outcome.points == 4 and outcome.failed == 2
    _, seq = sequential_run
    assert (tmp_path / "api" / "results.csv").read_bytes() == (seq / "results.csv").read_bytes()

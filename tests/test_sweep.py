"""The sweep package: axes, validation of every point, executors, streaming, resume, CSV, figures."""

from __future__ import annotations

import csv
import io
import json
import math
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from percopt_cli.core.errors import ArgumentError, ConfigError
from percopt_cli.runs import sweep
from percopt_cli.runs.sweep.figures import grid_stats, study_axes
from percopt_cli.runs.sweep.results import final_rows, unlock
from percopt_cli.runs.sweep.spec import parse_axis

ROOT = Path(__file__).resolve().parents[1]
BASE = ROOT / "configs" / "roundabout.yaml"


def write_sweep(tmp_path: Path, body: str, name: str = "s.yaml") -> Path:
    p = tmp_path / name
    p.write_text(f"base: {BASE}\n" + body)
    return p


# A toy point function: a deterministic function of the resolved config (its seed drives
# a numpy stream), failing for eta > 0.9. Module-level so process pools and Dask can run it.
def toy_point(task):
    cfg = task["config"]
    tau, eta, seed = cfg["simulation"]["tau"], cfg["controller"]["eta"], cfg["seed"]
    if eta > 0.9:
        raise ValueError(f"toy failure at eta={eta}")
    noise = float(np.random.default_rng(seed).standard_normal())
    return {"index": task["index"], "hash": task["hash"], "values": task["values"], "status": "ok", "error": None,
            "metrics": {"z_tail": tau * eta + 0.01 * noise, "diverged": 0},
            "bounds": {"rho_M1_printed": 2 * tau + eta, "rho_M1_corrected": tau + eta,
                       "certified_corrected": tau + eta < 1},
            "seconds": 0.0}


CALLS: list[int] = []


def counting_point(task):
    CALLS.append(task["index"])
    return toy_point(task)


# ------------------------------------------------------------------ axes and expansion


def test_axis_forms_match_numpy():
    ax = parse_axis("simulation.tau", {"linspace": [0.05, 1.0, 12]}, "grid")
    np.testing.assert_allclose(ax.values, np.linspace(0.05, 1.0, 12), rtol=0, atol=0)
    ax = parse_axis("perception.noise", {"logspace": [1e-3, 1e-1, 5]}, "grid")
    np.testing.assert_allclose(ax.values, [1e-3, 1e-2 / math.sqrt(10), 1e-2, 1e-1 / math.sqrt(10), 1e-1],
                               rtol=1e-12)
    assert parse_axis("seed", {"range": 4}, "grid").values == (0, 1, 2, 3)
    assert parse_axis("seed", {"range": [2, 9, 3]}, "grid").values == (2, 5, 8)
    assert parse_axis("controller.eta", [0.1, 0.2], "grid").values == (0.1, 0.2)


@pytest.mark.parametrize("raw, needle", [
    ({"linspace": [0, 1]}, "linspace takes [a, b, n]"),
    ({"logspace": [-3, -1, 5]}, "not exponents"),
    ({"range": 0}, "is empty"),
    ({"uniform": [0, 1]}, "random-draw law"),
    ({"bogus": 3}, "unknown axis form 'bogus'"),
    ([], "at least one value"),
    ("0.1", "expected a list of values"),
])
def test_bad_axis_forms_say_what_is_expected(raw, needle):
    with pytest.raises(ValueError, match=None) as exc:
        parse_axis("controller.eta", raw, "grid")
    assert needle in str(exc.value)


def test_grid_is_the_cartesian_product_first_axis_slowest():
    a = parse_axis("simulation.tau", [1, 2], "grid")
    b = parse_axis("controller.eta", [10, 20, 30], "grid")
    rows = sweep.expand_axes([a, b], "grid", None, 0)
    assert [(r["simulation.tau"], r["controller.eta"]) for r in rows] == [
        (1, 10), (1, 20), (1, 30), (2, 10), (2, 20), (2, 30)]


def test_random_draws_are_seeded_and_inside_their_laws():
    axes = [parse_axis("simulation.tau", {"uniform": [0.1, 0.3]}, "random"),
            parse_axis("perception.noise", {"loguniform": [1e-3, 1e-1]}, "random"),
            parse_axis("seed", {"range": 5}, "random"),
            parse_axis("controller.eta", [0.1, 0.2], "random")]
    one = sweep.expand_axes(axes, "random", 200, 3)
    two = sweep.expand_axes(axes, "random", 200, 3)
    other = sweep.expand_axes(axes, "random", 200, 4)
    assert one == two and one != other and len(one) == 200
    tau = np.array([r["simulation.tau"] for r in one])
    noise = np.array([r["perception.noise"] for r in one])
    assert tau.min() >= 0.1 and tau.max() < 0.3
    assert noise.min() >= 1e-3 and noise.max() < 1e-1
    # log-uniform: log10 of the draws is uniform on [-3, -1], mean -2 (std of the mean ~0.04)
    assert abs(np.log10(noise).mean() + 2) < 0.2
    assert {r["seed"] for r in one} == set(range(5))
    assert {r["controller.eta"] for r in one} == {0.1, 0.2}


# ------------------------------------------------------------------ validation before anything runs


def test_plan_resolves_each_point_and_hashes_config_and_compute(tmp_path):
    p = write_sweep(tmp_path, "set: {simulation.horizon: 7}\naxes:\n  controller.eta: [0.1, 0.2]\n"
                               "  seed: {range: 2}\ncompute: {simulate: {episodes: 3}, bounds: null}\n")
    plan = sweep.load_sweep(p)
    assert len(plan.points) == 4
    p1 = plan.points[1]
    assert p1.values == {"controller.eta": 0.1, "seed": 1}
    assert p1.config["controller"]["eta"] == 0.1 and p1.config["seed"] == 1
    assert p1.config["simulation"]["horizon"] == 7
    assert len({pt.hash for pt in plan.points}) == 4
    # the compute settings are part of the point hash
    p2 = write_sweep(tmp_path, "set: {simulation.horizon: 7}\naxes:\n  controller.eta: [0.1, 0.2]\n"
                                "  seed: {range: 2}\ncompute: {simulate: {episodes: 4}, bounds: null}\n", "t.yaml")
    assert sweep.load_sweep(p2).points[1].hash != p1.hash
    # config keys no point reads (train, dataset, name) are left out of the hash: still resumable
    p3 = write_sweep(tmp_path, "name: other\nset: {simulation.horizon: 7, train.lr: 0.5, dataset.n: 9}\n"
                                "axes:\n  controller.eta: [0.1, 0.2]\n  seed: {range: 2}\n"
                                "compute: {simulate: {episodes: 3}, bounds: null}\n", "u.yaml")
    plan3 = sweep.load_sweep(p3)
    assert plan3.points[1].config["train"]["lr"] == 0.5
    assert [q.hash for q in plan3.points] == [q.hash for q in plan.points]
    assert plan3.sweep_hash == plan.sweep_hash


def test_axis_naming_a_missing_config_path_is_one_line_with_the_line_number(tmp_path):
    p = write_sweep(tmp_path, "axes:\n  controller.eta: [0.1]\n  controler.tau: [1]\n  simulation.taus: [1]\n")
    with pytest.raises(ConfigError) as exc:
        sweep.load_sweep(p)
    probs = exc.value.problems
    assert len(probs) == 2
    assert probs[0].startswith(f"{p}:4: axes.controler.tau: no such config path: 'controler'")
    assert probs[1].startswith(f"{p}:5: axes.simulation.taus: no such config path: 'taus' is not a key of simulation")


def test_points_that_make_the_config_invalid_are_listed_with_their_index(tmp_path):
    p = write_sweep(tmp_path, "axes:\n  simulation.tau: [0.1, -1.0]\n  controller.eta: [0.2, 0.0]\n")
    with pytest.raises(ConfigError) as exc:
        sweep.load_sweep(p)
    probs = exc.value.problems
    # points 1 (eta=0), 2 (tau=-1) and 3 (both) are invalid; point 0 is fine
    assert any(s.startswith(f"{p}: point 1 (simulation.tau=0.1, controller.eta=0): controller.eta: must be > 0")
               for s in probs), probs
    assert any("point 2 (simulation.tau=-1, controller.eta=0.2): simulation.tau: must be > 0" in s for s in probs)
    assert sum("point 3 " in s for s in probs) == 2
    assert probs[-1] == f"{p}: 3 of 4 points make the base config invalid; narrow the axes"


def test_sweep_file_keys_are_validated(tmp_path):
    p = write_sweep(tmp_path, "axes: {controller.eta: [0.1]}\nmode: random\ncomptue: {}\n")
    with pytest.raises(ConfigError) as exc:
        sweep.load_sweep(p)
    text = "\n".join(exc.value.problems)
    assert text == f"{p}:4: comptue: unknown key; did you mean 'compute'?"
    p = write_sweep(tmp_path, "axes: {controller.eta: [0.1]}\nmode: random\n", "r.yaml")
    with pytest.raises(ConfigError) as exc:
        sweep.load_sweep(p)
    assert exc.value.problems == (f"{p}:1: (top level): mode random needs samples: N",)


def test_bad_set_in_the_sweep_file_names_the_sweep_file(tmp_path):
    p = write_sweep(tmp_path, "set: {simulation.tau: -2}\naxes: {controller.eta: [0.1]}\n")
    with pytest.raises(ConfigError) as exc:
        sweep.load_sweep(p)
    assert exc.value.problems == (f"{p}:2: set: simulation.tau: must be > 0 (got -2)",)


def test_repeated_points_are_refused(tmp_path):
    p = write_sweep(tmp_path, "axes: {controller.eta: [0.1, 0.1]}\n")
    with pytest.raises(ConfigError, match="resolve to the same config"):
        sweep.load_sweep(p)


# ------------------------------------------------------------------ executors give identical rows


@pytest.fixture(scope="module")
def dask_address():
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    yield cluster.scheduler_address
    cluster.close()


def grid_plan(tmp_path: Path):
    p = write_sweep(tmp_path, "axes:\n  simulation.tau: [0.1, 0.2, 0.4]\n  controller.eta: [0.2, 0.5, 0.95]\n"
                               "  seed: {range: 2}\n")
    return sweep.load_sweep(p)


def run(plan, out, scheduler, fn=toy_point, **kw):
    with sweep.open_executor(scheduler) as ex:
        prep = sweep.prepare_output(plan, out, resume=kw.pop("resume", False), force=kw.pop("force", False))
        return sweep.run_sweep(plan, prep, ex, point_fn=fn, **kw)


def test_sequential_local_pool_and_dask_give_the_same_rows(tmp_path, dask_address):
    plan = grid_plan(tmp_path)
    outs = {}
    for name, spec in [("seq", sweep.SchedulerSpec("sequential")), ("pool", sweep.SchedulerSpec("local", 2)),
                       ("dask", sweep.parse_scheduler(dask_address))]:
        outcome = run(plan, tmp_path / name, spec, figures=False)
        assert outcome.points == 18 and outcome.computed == 18
        assert outcome.failed == 6  # eta = 0.95 fails at every tau and seed
        outs[name] = (tmp_path / name / "results.csv").read_bytes()
    assert outs["seq"] == outs["pool"] == outs["dask"]
    rows = list(csv.DictReader(io.StringIO(outs["seq"].decode())))
    assert [int(r["index"]) for r in rows] == list(range(18))
    # values come from the point function, one per point (an independent recomputation)
    for r, pt in zip(rows, plan.points):
        if r["status"] == "ok":
            expect = toy_point(sweep.task_of(pt, plan.compute))["metrics"]["z_tail"]
            assert float(r["z_tail"]) == expect
        else:
            assert pt.values["controller.eta"] == 0.95
            assert r["error"] == "ValueError: toy failure at eta=0.95"
    # the streamed jsonl has exactly one line per point
    lines = (tmp_path / "dask" / "results.jsonl").read_text().splitlines()
    assert sorted(json.loads(s)["index"] for s in lines) == list(range(18))


def test_unreachable_scheduler_is_reported_within_the_timeout(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    with pytest.raises(ArgumentError) as exc:
        with sweep.open_executor(sweep.parse_scheduler(f"tcp://127.0.0.1:{port}"), connect_timeout=1.0):
            pass
    assert time.monotonic() - t0 < 8
    assert exc.value.problems[0].startswith(f"--scheduler tcp://127.0.0.1:{port}: cannot reach a Dask scheduler "
                                            "within 1 s")


@pytest.mark.parametrize("text, kind, workers", [("local", "local", None), ("local:3", "dask-local", 3),
                                                 ("sequential", "sequential", None)])
def test_scheduler_parsing(text, kind, workers):
    s = sweep.parse_scheduler(text)
    assert (s.kind, s.workers) == (kind, workers)


@pytest.mark.parametrize("text", ["local:0", "local:x", "tcp://", "http://h:1", "tcp://host"])
def test_bad_scheduler_strings(text):
    with pytest.raises(ArgumentError, match="--scheduler"):
        sweep.parse_scheduler(text)


# ------------------------------------------------------------------ streaming, kill, resume


class Stop(KeyboardInterrupt):
    pass


def test_resume_after_an_interrupted_run_computes_only_the_missing_points(tmp_path):
    plan = grid_plan(tmp_path)
    out = tmp_path / "out"
    seen = []

    def stop_after_5(n=1, **info):
        seen.append(n)
        if len(seen) == 5:
            raise Stop

    CALLS.clear()
    with pytest.raises(Stop):
        run(plan, out, sweep.SchedulerSpec("sequential"), fn=counting_point, progress=stop_after_5)
    work = sweep.partial_dir(out)
    assert not out.exists() and work.is_dir()  # never a complete-looking directory
    assert not (work / "results.csv").exists()
    assert len((work / "results.jsonl").read_text().splitlines()) == 5
    # a torn last line (a writer killed mid-line) is ignored
    with open(work / "results.jsonl", "a") as fh:
        fh.write('{"index": 7, "hash": "')
    # without --resume the unfinished sweep is not silently overwritten
    with pytest.raises(ArgumentError, match="pass --resume to continue it"):
        sweep.prepare_output(plan, out)
    CALLS.clear()
    prep = sweep.prepare_output(plan, out, resume=True)
    assert len(prep.done) == 4  # 5 rows, one of them failed (eta=0.95 at index 4): retried
    with sweep.open_executor(sweep.SchedulerSpec("sequential")) as ex:
        outcome = sweep.run_sweep(plan, prep, ex, point_fn=counting_point, figures=False)
    assert sorted(CALLS) == list(range(4, 18))
    assert outcome.computed == 14 and outcome.skipped == 4
    assert not work.exists()
    ref = run(plan, tmp_path / "ref", sweep.SchedulerSpec("sequential"), figures=False)
    assert ref.computed == 18
    assert (out / "results.csv").read_bytes() == (tmp_path / "ref" / "results.csv").read_bytes()
    # resuming a complete sweep reruns only its failed points
    CALLS.clear()
    outcome = run(plan, out, sweep.SchedulerSpec("sequential"), fn=counting_point, resume=True, figures=False)
    assert sorted(CALLS) == [i for i, p in enumerate(plan.points) if p.values["controller.eta"] == 0.95]
    assert (out / "results.csv").read_bytes() == (tmp_path / "ref" / "results.csv").read_bytes()


def test_an_output_dir_holding_a_different_sweep_is_refused(tmp_path):
    plan = grid_plan(tmp_path)
    out = tmp_path / "out"
    run(plan, out, sweep.SchedulerSpec("sequential"), figures=False)
    other = sweep.load_sweep(write_sweep(tmp_path, "axes: {controller.eta: [0.3, 0.4]}\n", "o.yaml"))
    with pytest.raises(ArgumentError) as exc:
        sweep.prepare_output(other, out, resume=True)
    assert "holds a different sweep" in exc.value.problems[0]
    with pytest.raises(ArgumentError, match="already exists; pass --force"):
        sweep.prepare_output(other, out)
    (tmp_path / "junk").mkdir()
    with pytest.raises(ArgumentError, match="is not a percopt sweep directory"):
        sweep.prepare_output(other, tmp_path / "junk", resume=True)
    # --force replaces it
    outcome = run(other, out, sweep.SchedulerSpec("sequential"), force=True, figures=False)
    assert outcome.points == 2
    assert json.loads((out / "spec.json").read_text())["sweep_hash"] == other.sweep_hash


def test_a_second_writer_on_the_same_partial_dir_is_refused(tmp_path):
    """The sweep holds its output's lock (core/atomic.py) from prepare_output to the end; another
    process's prepare_output of the same --out is refused (tests/test_locks.py: the lock itself)."""
    import subprocess
    import sys

    plan = grid_plan(tmp_path)
    sweep.prepare_output(plan, tmp_path / "out")
    other = ("import sys; from percopt_cli.runs import sweep; from percopt_cli.core.errors import BusyError\n"
             "try:\n    sweep.prepare_output(sweep.load_sweep(sys.argv[1]), sys.argv[2], resume=True)\n"
             "except BusyError as e:\n    print(e.problems[0])")
    try:
        got = subprocess.run([sys.executable, "-c", other, str(plan.source), str(tmp_path / "out")],
                             capture_output=True, text=True, check=True)
        assert "is being written by another percopt process" in got.stdout, got.stderr
    finally:
        unlock(sweep.partial_dir(tmp_path / "out"))
    assert not (tmp_path / ".out.lock").exists()


# ------------------------------------------------------------------ metrics, CSV, figures


def test_trajectory_metrics_against_direct_numpy():
    rng = np.random.default_rng(1)
    z = rng.random((3, 9))
    r = rng.random((3, 9))
    alive = np.ones((3, 9), dtype=bool)
    alive[2, 6:] = False  # episode 2 ended at sample 6
    z[2, 6:] = np.nan
    fault = np.zeros((3, 9), dtype=bool)
    fault[0, 3] = fault[1, 1] = True
    m = sweep.trajectory_metrics(z, r, alive, fault, ("ok", "ok", "diverged: nan"))
    tail = [z[0, 4:], z[1, 4:], z[2, 4:6]]
    assert m["z_tail"] == pytest.approx(np.concatenate(tail).mean(), rel=1e-15)
    assert m["r_err_tail"] == pytest.approx(np.concatenate([r[0, 4:], r[1, 4:], r[2, 4:6]]).mean(), rel=1e-15)
    assert m["z_final_mean"] == pytest.approx((z[0, 8] + z[1, 8]) / 2, rel=1e-15)
    assert m["z_final_max"] == max(z[0, 8], z[1, 8])
    assert m["z_max"] == np.nanmax(z)
    assert (m["diverged"], m["faults"], m["episodes"]) == (1, 2, 3)


def test_csv_has_one_row_per_point_with_axis_values_and_errors(tmp_path):
    plan = grid_plan(tmp_path)
    run(plan, tmp_path / "out", sweep.SchedulerSpec("sequential"), figures=False)
    rows = list(csv.DictReader(io.StringIO((tmp_path / "out" / "results.csv").read_text())))
    assert list(rows[0])[:6] == ["index", "simulation.tau", "controller.eta", "seed", "status", "error"]
    assert list(rows[0])[-1] == "hash"
    assert len(rows) == 18
    for r, p in zip(rows, plan.points):
        assert float(r["simulation.tau"]) == p.values["simulation.tau"]
        assert r["hash"] == p.hash
        assert (r["status"] == "error") == (p.values["controller.eta"] == 0.95)
        if r["status"] == "ok":
            assert r["rho_M1_corrected"] == repr(p.values["simulation.tau"] + p.values["controller.eta"])


def test_stability_map_and_line_figure_are_drawn(tmp_path):
    plan = grid_plan(tmp_path)
    outcome = run(plan, tmp_path / "map", sweep.SchedulerSpec("sequential"))
    assert outcome.figures == ("stability_map.png",)
    img = (tmp_path / "map" / "stability_map.png").read_bytes()
    assert img[:8] == b"\x89PNG\r\n\x1a\n" and len(img) > 10_000
    # the grid means over the seed axis feed the map: check one cell against the rows
    rows = final_rows(plan, tmp_path / "map")
    means, diverged, failed = grid_stats(plan, rows, study_axes(plan))
    cell = [r["metrics"]["z_tail"] for r in rows
            if r["values"]["simulation.tau"] == 0.2 and r["values"]["controller.eta"] == 0.5]
    assert means["z"][1, 1] == pytest.approx(np.mean(cell), rel=1e-15)
    assert failed[:, 2].all() and not failed[:, :2].any()
    one = sweep.load_sweep(write_sweep(tmp_path, "axes: {controller.eta: [0.2, 0.4, 0.6]}\n", "one.yaml"))
    outcome = run(one, tmp_path / "line", sweep.SchedulerSpec("sequential"))
    assert outcome.figures == ("sweep.png",)
    assert (tmp_path / "line" / "sweep.png").read_bytes()[:4] == b"\x89PNG"

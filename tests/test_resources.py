"""Resource estimates before work starts: honest against real allocations, refusals before any output.

Tolerances (the estimates are meant to be upper bounds that are not far off):

* the recorded arrays of a run: exactly their ``nbytes`` (within 1%);
* tracemalloc peaks of a run, a renderer's set-up and gen-data: at most the estimate, and
  the estimate at most 3x the peak (2x for the renderer);
* run.mcap: the estimate counts the bytes before zstd, so it is at least the file and at
  most 3x it; a dataset's files: within 1%;
* the network's working memory (a fresh process's peak RSS growth over one pass): at most
  the estimate, and the estimate at most 2x it.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from percopt_cli.cli.main import app
from percopt_cli.core import resources
from percopt_cli.core.config import load_config
from percopt_cli.core.errors import ResourceError
from percopt_cli.core.resources import Footprint, Part, format_bytes
from percopt_cli.imaging.effects import coverage_table
from percopt_cli.imaging.footprint import render_setup_bytes
from percopt_cli.runs import footprint as footprints

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "roundabout.yaml"
GiB = 1 << 30


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)


@pytest.mark.parametrize("n, text", [(0, "0 B"), (1023, "1023 B"), (1024, "1.0 KiB"), (2.18 * 2**40, "2.2 TiB"),
                                     (24 * GiB, "24 GiB"), (9.96 * GiB, "10 GiB"), (3.07 * 2**60, "3.1 EiB")])
def test_format_bytes(n, text):
    assert format_bytes(n) == text


def test_check_names_the_parts_that_matter_and_disk_is_soft(tmp_path):
    fp = Footprint("simulate", "9 episodes x 9 samples",
                   (Part("a", 90 * GiB, "lower --episodes"), Part("b", 5 * GiB, "lower substeps"), Part("c", 1, "")),
                   (Part("d", 10 * GiB, "lower horizon"),), tmp_path / "run")
    with pytest.raises(ResourceError) as exc:
        resources.check(fp, memory=24 * GiB, disk=1 * GiB)
    assert exc.value.problems == (
        "simulate needs about 95 GiB of memory for 9 episodes x 9 samples (24 GiB available); lower --episodes",
        f"simulate needs about 10 GiB of disk in {tmp_path} for 9 episodes x 9 samples (1.0 GiB free there); "
        f"lower horizon, {resources.SPACE_HINT}",
    )
    with pytest.raises(ResourceError) as exc:
        resources.check(fp, memory=24 * GiB, disk=1 * GiB, space_check=False)
    assert len(exc.value.problems) == 1 and "memory" in exc.value.problems[0]
    resources.check(fp, memory=100 * GiB, disk=11 * GiB)  # fits: no error


def test_the_machine_is_asked_honestly(tmp_path):
    import psutil

    assert 0 < resources.available_memory() <= psutil.virtual_memory().total
    import shutil

    assert resources.free_disk(tmp_path / "not" / "yet") == pytest.approx(shutil.disk_usage(tmp_path).free, rel=0.01)


# ------------------------------------------------------------------ simulate


def _experiment(*sets):
    from percopt_cli.runs.experiment import Experiment

    exp = Experiment.from_config(load_config(CONFIG, list(sets)))
    exp.estimator  # noqa: B018
    return exp


def test_recorded_arrays_are_exactly_their_estimate():
    from percopt_cli.runs import simulate as sim

    exp = _experiment("simulation.episodes=40", "simulation.horizon=25", "simulation.log_episodes=3")
    run = sim.run_experiment(exp, keep_images=3)
    fp = sim.footprint(exp, keep_images=3)
    parts = {p.name: p.nbytes for p in fp.memory}
    arrays = sum(v.nbytes for tr in (run.perception, run.oracle) for v in vars(tr).values()
                 if isinstance(v, np.ndarray))
    estimate = parts["recorded samples"] + parts["camera images kept"] + parts["continuous-time path"]
    assert estimate == pytest.approx(arrays, rel=0.01)
    assert parts["camera images kept"] == run.perception.images.nbytes


def test_the_recorder_allocates_exactly_the_arrays_its_estimate_adds_up():
    """runs/simulate._Recorder allocates from footprints.recorder_arrays: every array it holds
    is on the list, and recorder_bytes is their nbytes to the byte."""
    from percopt_cli.runs.simulate import _Recorder

    E, S, n, m, n_obs = 7, 11, 3, 2, 4
    rec = _Recorder(E, S, n, m, n_obs, dense=0, substeps=4)
    held = {k: v for k, v in vars(rec).items() if isinstance(v, np.ndarray)}
    assert set(held) == set(footprints.recorder_arrays(E, S, n, m, n_obs))
    assert sum(v.nbytes for v in held.values()) == footprints.recorder_bytes(E, S, n, m, n_obs)
    with_conf = footprints.recorder_bytes(E, S, n, m, n_obs, confidence=True)
    assert with_conf - footprints.recorder_bytes(E, S, n, m, n_obs) == 8 * E * S  # one float64 per sample


def test_a_runs_peak_memory_is_under_its_estimate(tmp_path):
    """Many episodes, few samples, no images: the per-episode parts dominate (tracemalloc sees numpy)."""
    from percopt_cli.io.runlog import write_run
    from percopt_cli.runs import simulate as sim
    from percopt_cli.runs.report import summarize

    exp = _experiment("simulation.episodes=3000", "simulation.horizon=8", "simulation.log_images=false")
    fp = sim.footprint(exp, keep_images=0)
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        run = sim.run_experiment(exp, keep_images=0)
        summarize(run)
        write_run(tmp_path / "run.mcap", run, exp.config)
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    without_constants = fp.memory_bytes - footprints.FIGURES - resources.FIXED
    assert peak <= without_constants <= 3 * peak


def test_the_renderers_set_up_is_under_its_estimate():
    from percopt_cli.imaging.render import Renderer

    cfg = load_config(CONFIG, ["camera.size=64"])
    coverage_table.cache_clear()  # a renderer's own set-up, as in a fresh process (the table is kept per process)
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        Renderer.from_config(cfg).render(np.array([[0.0, -0.14, 0.0]]), np.random.default_rng(0))
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    est = render_setup_bytes(64)
    assert peak <= est <= 2 * peak


def test_run_mcap_is_under_its_estimate(tmp_path):
    from percopt_cli.io.runlog import write_run
    from percopt_cli.runs import simulate as sim

    for sets, keep in [(("simulation.episodes=64", "simulation.horizon=60", "simulation.log_episodes=2"), 2),
                       (("simulation.episodes=500", "simulation.horizon=20", "simulation.log_images=false"), 0)]:
        exp = _experiment(*sets)
        run = sim.run_experiment(exp, keep_images=keep)
        path = write_run(tmp_path / "run.mcap", run, exp.config)
        fp = sim.footprint(exp, keep_images=keep)
        mcap = sum(p.nbytes for p in fp.disk if p.name.startswith("run.mcap"))
        size = path.stat().st_size
        assert size <= mcap <= 3 * size, (sets, size, mcap)
        path.unlink()


# ------------------------------------------------------------------ gen-data


def test_a_datasets_files_and_memory_match_their_estimate(tmp_path, monkeypatch):
    from percopt_cli.io.dataset import write_dataset

    seen = []
    real = resources.check
    monkeypatch.setattr(resources, "check", lambda fp, **kw: (seen.append(fp), real(fp, **kw))[1])
    cfg = load_config(ROOT / "configs" / "paper.yaml", ["dataset.shard_size=300", "dataset.chunk_size=256"])
    coverage_table.cache_clear()  # the renderer's set-up included, as in a fresh process
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        write_dataset(cfg, tmp_path / "ds", n=700, workers=1)
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    fp = seen[-1]
    size = sum(f.stat().st_size for f in (tmp_path / "ds").iterdir())
    assert fp.disk_bytes == pytest.approx(size, rel=0.01)
    assert peak <= fp.memory_bytes <= 3 * peak


# ------------------------------------------------------------------ the network


_RSS = """
import sys, torch
torch.set_num_threads(1)
from percopt_cli.core.config import load_config
from percopt_cli.perception.footprint import network_footprint
from percopt_cli.perception.model import PerceptionNet, resolve_architecture

def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024

def mark():  # reset the peak RSS (VmHWM) to the current RSS
    open("/proc/self/clear_refs", "w").write("5")
    return status("VmRSS")

arch = resolve_architecture(load_config(sys.argv[1]).model, 64, 100)
fp = network_footprint(arch)
m = PerceptionNet(arch)
B = int(sys.argv[3])
x = torch.randn(B, 3, 64, 64)
if sys.argv[2] == "train":
    m.train()
    def step(x):
        out = m.forward_float(x)
        sum(v.float().pow(2).mean() for v in out.values() if v.is_floating_point()).backward()
    step(x[:2]); base = mark(); step(x); print(status("VmHWM") - base, B * fp.train_per_image)
else:
    m.eval()
    with torch.inference_mode():
        m.forward_float(x[:2]); base = mark(); m.forward_float(x); print(status("VmHWM") - base, B * fp.infer_per_image)
"""


@pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(), reason="needs Linux's resettable peak RSS")
@pytest.mark.parametrize("mode, batch", [("train", 256), ("infer", 1024)])
def test_the_networks_working_memory_is_under_its_estimate(mode, batch):
    """A fresh process's peak RSS growth over one pass of ``batch`` images (its torch allocations
    are invisible to tracemalloc)."""
    out = subprocess.run([sys.executable, "-c", _RSS, str(CONFIG), mode, str(batch)], capture_output=True,
                         text=True, check=True)
    grew, estimate = map(int, out.stdout.split())
    assert grew <= estimate <= 2 * grew, (grew, estimate)


@pytest.mark.parametrize("stem, stride, width, depth", [("patch", 4, 32, [2]), ("conv", 2, 16, [1, 1, 1]),
                                                        ("resnet", 4, 16, [2, 2, 2, 2]), ("conv", 1, 8, [1, 2]),
                                                        ("patch", 2, 24, [3, 1])])
def test_the_config_only_lower_bound_is_below_the_networks_saved_bytes(stem, stride, width, depth):
    """train refuses a network that cannot fit before torch loads, from a lower bound on the
    bytes the backward pass keeps per image; it must never exceed the network's own count."""
    from percopt_cli.cli.train import saved_lower_bound
    from percopt_cli.perception.footprint import _saved_bytes
    from percopt_cli.perception.model import build_model, resolve_architecture

    cfg = load_config(CONFIG, ["model.preset=custom", f"model.stem={stem}", f"model.stem_stride={stride}",
                               f"model.width={width}", f"model.depth={depth}"])
    arch = resolve_architecture(cfg.model, 64, 0)
    per_image = _saved_bytes(build_model(arch, seed=0), 2, 64) - _saved_bytes(build_model(arch, seed=0), 1, 64)
    lb = saved_lower_bound(cfg.model, 64)
    assert 0 < lb <= per_image, (lb, per_image)


# ------------------------------------------------------------------ refusals


def _only_errors(result) -> list[str]:
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert all(ln.startswith("error: ") for ln in lines), result.stderr
    return lines


def test_simulate_refuses_the_issues_job_before_anything_exists(tmp_path):
    out = tmp_path / "run"
    res = invoke("simulate", CONFIG, "--out", out, "--episodes", "100000", "--set", "simulation.horizon=1000000")
    assert res.exit_code == 2
    lines = _only_errors(res)
    assert lines[0].startswith("error: simulate needs about ") and "TiB of memory for 100,000 episodes x " \
        "1,000,001 samples (" in lines[0] and lines[0].endswith("available); lower --episodes or simulation.horizon")
    assert list(tmp_path.iterdir()) == []  # no output, no partial, no lock file


def test_gen_data_refuses_a_dataset_no_disk_holds_and_no_space_check_lets_it_start(tmp_path, monkeypatch):
    res = invoke("gen-data", CONFIG, "--out", tmp_path / "d", "--n", "1000000000")
    assert res.exit_code == 2
    (line,) = _only_errors(res)
    assert line.startswith("error: gen-data needs about 11 TiB of disk in ") and "for 1,000,000,000 images of 64x64" \
        in line and line.endswith(resources.SPACE_HINT)
    assert list(tmp_path.iterdir()) == []
    # a volume reported full: refused; with --no-space-check it starts (and here finishes)
    monkeypatch.setattr(resources, "free_disk", lambda path: 0)
    small = ["--n", "20", "--workers", "1", "--set", "render.difficulty=paper"]
    res = invoke("gen-data", CONFIG, "--out", tmp_path / "d", *small)
    assert res.exit_code == 2 and "(0 B free there)" in res.stderr
    res = invoke("gen-data", CONFIG, "--out", tmp_path / "d", *small, "--no-space-check")
    assert res.exit_code == 0, res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]


def test_train_and_evaluate_refuse_before_their_output_exists(tiny_dataset, tmp_path, monkeypatch):
    paper = ROOT / "configs" / "paper.yaml"
    quick = ["--set", "model.preset=tiny", "--set", "train.batch_size=32", "--set", "train.delta=0.1", "--threads", "1",
             "--quiet"]
    res = invoke("train", paper, "--data", tiny_dataset, "--out", tmp_path / "m", "--epochs", "1", *quick)
    assert res.exit_code == 0, res.stderr
    monkeypatch.setattr(resources, "available_memory", lambda: 64 << 20)  # now a 64 MiB machine
    res = invoke("train", paper, "--data", tiny_dataset, "--out", tmp_path / "m2", "--epochs", "1", *quick)
    assert res.exit_code == 2
    (line,) = _only_errors(res)
    assert line.startswith("error: train needs about ") and "of memory for 300 images, batches of 32 (64 MiB " \
        "available)" in line
    res = invoke("evaluate", tmp_path / "m", "--data", tiny_dataset, "--out", tmp_path / "ev", "--threads", "1")
    assert res.exit_code == 2
    (line,) = _only_errors(res)
    assert line.startswith("error: evaluate needs about ") and "(64 MiB available)" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]


def test_a_single_loop_refuses_in_the_api_too():
    """simulate() checks its own loop before it allocates (sweep points, the Python API)."""
    from percopt_cli.runs.simulate import simulate

    exp = _experiment("simulation.horizon=100000000")
    with pytest.raises(ResourceError, match=r"the perception loop needs about .* of memory for 1,000 episodes"):
        simulate(exp, episodes=1000)


def test_estimates_are_plain_numbers_of_the_config():
    """No estimate allocates what it estimates: a 10^12-episode config is estimated in microseconds."""
    cfg = load_config(CONFIG, ["simulation.episodes=1000000000000", "simulation.horizon=1000000000"])
    fp = footprints.simulate_footprint(cfg, keep_images=4)
    assert fp.memory_bytes > 10**20 and json.dumps([p.nbytes for p in fp.memory])


def test_sweep_refuses_points_that_cannot_fit_before_anything_exists(tmp_path):
    spec = tmp_path / "big.yaml"
    spec.write_text(f"base: {CONFIG}\nset: {{simulation.horizon: 1000000}}\naxes:\n  controller.eta: [0.1, 0.2]\n"
                    "compute:\n  simulate: {episodes: 100000}\n")
    res = invoke("sweep", spec, "--out", tmp_path / "o", "--scheduler", "sequential")
    assert res.exit_code == 2
    (line,) = _only_errors(res)
    assert line.startswith("error: sweep needs about ") and "of memory for 2 points 1 at a time (the largest, " \
        "controller.eta=0.1: 100,000 episodes x 1,000,001 samples)" in line
    assert line.endswith("lower compute.simulate.episodes or simulation.horizon")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["big.yaml"]


def test_sweep_points_add_up_over_the_pool_and_fit_each_dask_worker():
    base = load_config(CONFIG, ["simulation.horizon=1000"])
    from percopt_cli.core.config import config_to_dict

    small, big = config_to_dict(base), config_to_dict(load_config(CONFIG, ["simulation.horizon=9000"]))
    one = footprints.sweep_point_bytes(big, 100)
    assert one == sum(p.nbytes for p in footprints.loop_parts(base.model_copy(update={
        "simulation": base.simulation.model_copy(update={"horizon": 9000})}), episodes=100, dense=False))
    fp = footprints.sweep_footprint([small, big, big], 100, 2, ["a", "b", "c"])
    parts = {p.name: p.nbytes for p in fp.memory}
    assert parts["points running at once"] == 2 * one  # the two largest run together
    assert parts["worker processes"] == 2 * footprints.WORKER_PROCESS
    assert "(the largest, b: 100 episodes x 9,001 samples)" in fp.job

    class FakeClient:
        def scheduler_info(self):
            return {"workers": {"tcp://w1": {"memory_limit": 8 << 30}, "tcp://w2": {"memory_limit": one // 2}}}

    class FakeExecutor:
        client = FakeClient()
        spec = type("S", (), {"kind": "dask"})()

    from percopt_cli.runs.footprint import check_points_fit_workers
    from percopt_cli.runs.sweep import Point, SweepPlan

    plan = SweepPlan(Path("s.yaml"), None, (), (Point(0, {"x": 1}, big, "h"),), {"simulate": {"episodes": 100}},
                     {}, "hash")
    with pytest.raises(ResourceError, match=r"on the smallest Dask worker\); lower compute.simulate.episodes"):
        check_points_fit_workers(plan, FakeExecutor())


def test_a_large_network_is_measured_on_the_meta_device_to_the_same_bytes(monkeypatch):
    """The passes run on torch's meta device when they would be expensive: shapes only, the same
    bytes as the real passes (within 2%: a tensor saved twice may count twice there)."""
    from percopt_cli.perception import footprint
    from percopt_cli.perception.model import resolve_architecture

    for preset in ("default", "paper", "tiny"):
        arch = resolve_architecture(load_config(CONFIG, [f"model.preset={preset}"]).model, 64, 100)
        footprint.network_footprint.cache_clear()
        real = footprint.network_footprint(arch)
        monkeypatch.setattr(footprint, "CPU_FLOPS", 0.0)
        footprint.network_footprint.cache_clear()
        meta = footprint.network_footprint(arch)
        monkeypatch.undo()
        assert meta.params == real.params
        assert meta.train_per_image == pytest.approx(real.train_per_image, rel=0.02)
        assert meta.infer_per_image == pytest.approx(real.infer_per_image, rel=0.02)
    footprint.network_footprint.cache_clear()

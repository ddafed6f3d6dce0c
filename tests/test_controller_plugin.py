"""Your own controller (``controller.kind: python``): the loop, its twin, the logs and report, bad factories."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest
from typer.testing import CliRunner

import percopt_cli as pc
from percopt_cli.cli.main import app
from percopt_cli.core.errors import ConfigError, SimulationError
from percopt_cli.runs.simulate import run_experiment

SMALL = ["simulation.horizon=30", "simulation.episodes=3", "perception.kind=noisy", "perception.noise=0.01"]

CONTROLLERS = '''
import numpy as np
from percopt_cli.control.controller import step as algorithm1_step

class Algorithm1Again:
    """Algorithm 1 written as a plug-in: its own u_{k-1} and waypoint, the experiment's parts."""
    def __init__(self, experiment):
        self.loop = experiment.loop
        self.resets = []
    def reset(self, episodes):
        self.resets.append(episodes)
        self.u = np.broadcast_to(self.loop.u0, (episodes, self.loop.plant.m)).copy()
        self.wp = np.zeros(episodes, dtype=np.int64)
    def step(self, x_hat, k):
        loop = self.loop
        t = k * loop.tau
        self.wp = loop.schedule.update(self.wp, t, x_hat)
        _, a, b = loop.free_space(x_hat, t)
        H, _ = loop.plant.output_map(t)
        self.u, _ = algorithm1_step(self.u, x_hat, k, loop.cost, loop.uc, loop.eta,
                                    r_d=loop.schedule.target(self.wp), a=a, b=b, H=H)
        return self.u

class Constant:
    def __init__(self, experiment, u):
        self.u = np.asarray(u, dtype=float)
    def reset(self, episodes):
        self.E = episodes
    def step(self, x_hat, k):
        return np.tile(self.u, (self.E, 1))

def make_again(experiment):
    return Algorithm1Again(experiment)

def make_constant(experiment, u=(0.0, 0.0)):
    return Constant(experiment, u)

class NoStep:
    def reset(self, episodes):
        pass

def make_nostep(experiment):
    return NoStep()

def make_wild(experiment):
    return Constant(experiment, (3.0, 0.0))
'''


@pytest.fixture()
def ctl(tmp_path, monkeypatch):
    (tmp_path / "my_controllers.py").write_text(textwrap.dedent(CONTROLLERS))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "my_controllers"


def test_algorithm_1_as_a_plug_in_reproduces_the_built_in_loop_and_its_twin(ctl):
    ref = run_experiment(pc.load_config("roundabout", SMALL))
    exp = pc.experiment(pc.load_config("roundabout", SMALL + ["controller.kind=python",
                                                              f"controller.factory={ctl}:make_again"]))
    run = run_experiment(exp)
    for label in ("perception", "oracle"):
        a, b = getattr(ref, label), getattr(run, label)
        np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-12)
        np.testing.assert_allclose(b.x, a.x, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(b.fault, a.fault)
    assert exp.controller.resets == [3, 3]  # one controller, reset before each loop


def test_a_constant_controller_is_applied_and_recorded(ctl):
    cfg = pc.load_config("roundabout", SMALL + ["controller.kind=python", f"controller.factory={ctl}:make_constant",
                                                "controller.params={u: [-0.6, -0.14]}"])
    run = pc.simulate(cfg)
    assert np.all(run.perception.u == [-0.6, -0.14]) and np.all(run.oracle.u == [-0.6, -0.14])
    assert run.config["controller"]["kind"] == "python"


@pytest.mark.parametrize("overrides, needle", [
    (["controller.kind=python"], "a python controller needs controller.factory"),
    (["controller.kind=python", "controller.factory=no_such_module_xyz:make"],
     "controller.factory: cannot import 'no_such_module_xyz'"),
    (["controller.kind=python", "controller.factory=my_controllers:make_nostep"], "it lacks step"),
])
def test_bad_controller_factories_are_one_line(ctl, overrides, needle):
    with pytest.raises(ConfigError) as err:
        _ = pc.experiment(pc.load_config("roundabout", SMALL + overrides)).controller
    assert needle in str(err.value) and "\n" not in str(err.value)


def test_an_input_outside_uc_names_the_bound(ctl):
    cfg = pc.load_config("roundabout", SMALL + ["controller.kind=python", f"controller.factory={ctl}:make_wild"])
    with pytest.raises(SimulationError, match=r"outside U_c: U_c is the box lower \[-1.0, -1.0\], upper \[1.0, 1.0\]"):
        pc.simulate(cfg)


@pytest.mark.slow
def test_simulate_report_and_bounds_through_the_cli(ctl, tmp_path):
    sets = [a for o in ["simulation.horizon=12", "simulation.log_episodes=1", "controller.kind=python",
                        f"controller.factory={ctl}:make_again"] for a in ("--set", o)]
    runner = CliRunner()
    out = tmp_path / "run"
    r = runner.invoke(app, ["simulate", str(pc_config()), "--out", str(out), *sets])
    assert r.exit_code == 0, r.stderr
    log = pc.read_run(out / "run.mcap")
    assert log.config().controller.factory == f"{ctl}:make_again"
    r = runner.invoke(app, ["report", str(out / "run.mcap"), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 0, r.stderr
    r = runner.invoke(app, ["bounds", str(pc_config()), *sets])
    assert "Theorem 1 covers Algorithm 1 only" in r.stderr
    bad = runner.invoke(app, ["simulate", str(pc_config()), "--out", str(tmp_path / "bad"), "--set",
                              "controller.kind=python", "--set", f"controller.factory={ctl}:make_nostep"])
    assert bad.exit_code == 2 and not (tmp_path / "bad").exists()
    assert [ln for ln in bad.stderr.splitlines() if ln.startswith("error:")] == [
        ln for ln in bad.stderr.splitlines() if "lacks step" in ln]


def pc_config():
    from percopt_cli.core.shipped import shipped_path

    return shipped_path("roundabout")

"""Your own plant and estimator (``plant.kind: python``, ``perception.kind: python``): the same loop, clear errors."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest
from typer.testing import CliRunner

from percopt_cli.cli.main import app
from percopt_cli.core.config import load_config
from percopt_cli.perception.estimators import ExactEstimator
from percopt_cli.runs.simulate import simulate

A = [[-2.0, 0.0], [0.0, -3.0]]
B = [[2.0, 0.0], [0.0, 3.0]]
LTI = ["plant.kind=lti", f"plant.A={A}", f"plant.B={B}", "simulation.horizon=40", "cost.barrier=false",
       "scene.obstacles=[]"]

PLANTS = '''
import numpy as np

class Lag:
    """x' = A x + B u with the same A, B as the test's lti plant: h(u) = -A^-1 B u = u, H = I."""
    n, m = 2, 2
    def __init__(self, a=(-2.0, -3.0)):
        self.A = np.diag(a); self.B = -self.A
    def f(self, x, u, t):
        return x @ self.A.T + u @ self.B.T
    def h(self, u, t):
        return np.array(u, dtype=float)
    def H(self, t):
        return np.eye(2)
    def constants(self):
        return {"d1": 1.0 / 6.0, "d2": 0.25, "d3": 4.0, "l_hu": 1.0, "sigma_w": 0.0}

def make_lag(**kw):
    return Lag(**kw)

class NoH:
    n, m = 2, 2
    def f(self, x, u, t): return x
    def h(self, u, t): return u

def make_noh():
    return NoH()

class Curved(Lag):
    def h(self, u, t):
        return np.asarray(u, dtype=float) ** 3  # not affine in u

def make_curved():
    return Curved()

def make_wrong_shape():
    p = Lag()
    p.f = lambda x, u, t: x[:, :1]
    return p

def broken():
    raise RuntimeError("no plant today")

class Exact:
    needs_images = False
    def estimate(self, obs):
        return np.asarray(obs, dtype=float)[:, :2].copy()

def make_estimator(config, scale=1.0):
    assert config.perception.kind == "python"
    return Exact()

def make_nothing(config):
    return object()
'''


@pytest.fixture()
def plugins(tmp_path, monkeypatch):
    (tmp_path / "my_plugins.py").write_text(textwrap.dedent(PLANTS))
    monkeypatch.syspath_prepend(str(tmp_path))
    return "my_plugins"


def test_a_python_plant_runs_the_same_loop_as_the_builtin_lti(plugins):
    ref = simulate(load_config(None, LTI), ExactEstimator(), episodes=3)
    cfg = load_config(None, LTI[1:] + ["plant.kind=python", f"plant.factory={plugins}:make_lag"])
    got = simulate(cfg, ExactEstimator(), episodes=3)
    for name in ("x", "u", "u_star", "z_norm", "r_err"):
        np.testing.assert_allclose(getattr(got, name), getattr(ref, name), rtol=0, atol=1e-12, err_msg=name)


def test_bounds_derive_uses_the_plants_constants_and_matches_the_lti_derivation(plugins):
    import percopt_cli as pc

    ref = pc.bounds(load_config(None, LTI), derive=True, variant="corrected")
    cfg = load_config(None, LTI[1:] + ["plant.kind=python", f"plant.factory={plugins}:make_lag"])
    got = pc.bounds(cfg, derive=True, variant="corrected")
    for name in ("d1", "d2", "d3", "mu", "l_x", "l_hu", "l_u", "sigma_w", "drift"):
        # the lti derivation solves A^T P + P A = -I: P = diag(1/4, 1/6), which constants() states by hand
        assert getattr(got.inputs, name) == pytest.approx(getattr(ref.inputs, name), rel=1e-12), name
    assert got.inputs.sources["d3"] == "plant: constants() of plant.factory"


def test_a_python_plant_without_constants_names_what_to_give_by_hand(plugins):
    import percopt_cli as pc

    cfg = load_config(None, LTI[1:] + ["plant.kind=python", f"plant.factory={plugins}:make_lag"])
    with pytest.MonkeyPatch.context() as mp:
        import my_plugins

        mp.delattr(my_plugins.Lag, "constants")
        report = pc.bounds(cfg, derive=True)  # an uncertified report that names what to give (issue 32)
    assert not report.certified and "d3" in report.missing
    assert any("bounds.constants.d3: the python plant gives no d3" in p for p in report.verdict_lines())


def test_a_python_estimator_factory(plugins):
    cfg = load_config(None, ["simulation.horizon=20", "perception.kind=python",
                             f"perception.factory={plugins}:make_estimator", "perception.params={scale: 2.0}"])
    got = simulate(cfg, episodes=2)
    ref = simulate(load_config(None, ["simulation.horizon=20"]), ExactEstimator(), episodes=2)
    np.testing.assert_array_equal(got.x_hat, ref.x_hat)


@pytest.mark.parametrize("sets, expect", [
    (["plant.kind=python"], "a python plant needs plant.factory"),
    (["plant.kind=python", "plant.factory=not a spec"], "plant.factory: must be 'package.module:function'"),
    (["plant.kind=python", "plant.factory=no_such_module_xyz:make"], "plant.factory: cannot import 'no_such_module_xyz'"),
    (["plant.kind=python", "plant.factory=my_plugins:absent"], "module 'my_plugins' has no attribute 'absent'"),
    (["plant.kind=python", "plant.factory=my_plugins:make_noh"], "it lacks H"),
    (["plant.kind=python", "plant.factory=my_plugins:make_curved"], "not H u + c"),
    (["plant.kind=python", "plant.factory=my_plugins:make_wrong_shape"], "f(x, u, t) returned shape [3, 1]"),
    (["plant.kind=python", "plant.factory=my_plugins:broken"], "raised RuntimeError: no plant today"),
    (["plant.kind=python", "plant.factory=my_plugins:make_lag", "plant.params={mass: 3}"], "cannot be called"),
    (["perception.kind=python", "perception.factory=my_plugins:make_nothing"], "lacks estimate, needs_images"),
])
def test_bad_factories_are_one_line_and_exit_2(plugins, tmp_path, sets, expect):
    args = ["simulate", "configs/roundabout.yaml", "--out", str(tmp_path / "run"), "--episodes", "1",
            "--set", "simulation.horizon=5"]
    for s in sets:
        args += ["--set", s]
    r = CliRunner().invoke(app, args)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.exit_code == 2, r.stdout + r.stderr
    assert len(lines) == 1 and expect in lines[0], lines
    assert not (tmp_path / "run").exists()

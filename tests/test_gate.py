"""The motion gate: the unicycle's displacement bound, and the steps the loop holds with it."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from percopt_cli.control.plant import Disturbance, Unicycle
from percopt_cli.core.config import load_config
from percopt_cli.runs.experiment import Experiment
from percopt_cli.runs.report import summarize
from percopt_cli.runs.simulate import RunResult, simulate


def _flow(plant: Unicycle, x0: np.ndarray, u: np.ndarray, tau: float) -> np.ndarray:
    """The position after ``tau`` with ``u`` held: scipy at tight tolerance (the reference)."""
    sol = solve_ivp(lambda t, y: plant.f(y[None], u[None], t)[0], (0.0, tau), x0, rtol=1e-10, atol=1e-12)
    return sol.y[:2, -1]


@pytest.mark.parametrize("amplitude, tau", [(0.0, 0.05), (0.3, 0.05), (0.0, 1.0), (0.3, 1.0)])
def test_the_unicycle_never_moves_farther_than_its_displacement_bound(amplitude, tau):
    dist = Disturbance() if amplitude == 0 else Disturbance("sine", np.array([amplitude, -amplitude]), 2.0, 0.3)
    plant = Unicycle(kappa=4.0, disturbance=dist)
    rng = np.random.default_rng(3)
    x0 = np.column_stack([rng.uniform(-1, 1, (200, 2)), rng.uniform(-np.pi, np.pi, 200)])
    u = rng.uniform(-1, 1, (200, 2))
    bound = plant.displacement_bound(x0[:, :2], u, tau)
    moved = np.array([np.linalg.norm(_flow(plant, x0[i], u[i], tau) - x0[i, :2]) for i in range(200)])
    assert np.all(moved <= bound * (1 + 1e-9))
    # Not vacuous: heading straight at the target the vehicle covers xi (1 - exp(-kappa tau)),
    # within (1 - e^-0.2) / 0.2 = 91 % of the bound at tau = 0.05 s.
    if amplitude == 0 and tau == 0.05:
        aligned = np.column_stack([x0[:, :2], np.arctan2(u[:, 1] - x0[:, 1], u[:, 0] - x0[:, 0])])
        xi = np.linalg.norm(u - x0[:, :2], axis=1)
        got = np.array([np.linalg.norm(_flow(plant, aligned[i], u[i], tau) - x0[i, :2]) for i in range(200)])
        np.testing.assert_allclose(got, xi * (1 - np.exp(-4.0 * tau)), rtol=1e-7)
        assert np.all(got >= 0.9 * bound)


class _PoseImages:
    """A stand-in renderer whose 'images' are the poses, so an image estimator can read them back."""

    def render(self, pose, rng):
        return np.array(pose, dtype=np.float64, copy=True)


class _Misreads:
    """An image estimator that reads the position exactly, except a wild estimate every 7th sample of episode 1."""

    needs_images = True

    def __init__(self, offset: float = 0.5) -> None:
        self.k = 0
        self.offset = offset

    def estimate(self, frames):
        x = np.asarray(frames, dtype=np.float64)[:, :2].copy()
        if self.k % 7 == 3:
            x[1] += self.offset
        self.k += 1
        return x


def _experiment(overrides):
    exp = Experiment.from_config(load_config(None, ["simulation.horizon=40", *overrides]), estimator=_Misreads())
    exp.__dict__["renderer"] = _PoseImages()
    return exp


def test_a_one_frame_misreading_holds_its_step_and_the_next_and_is_never_acted_on():
    tr = simulate(_experiment([]), episodes=3, keep_dense=False)
    want = np.zeros((3, 41), dtype=bool)
    want[1, 3::7] = True  # the misreading jumps away from the previous estimate
    want[1, 4::7] = True  # and the next, correct estimate jumps back
    np.testing.assert_array_equal(tr.gated, want)
    np.testing.assert_array_equal(tr.held, want)  # no confidence here: every held step is gated
    assert not tr.fault.any()
    np.testing.assert_array_equal(tr.u[1, 3::7], tr.u[1, 2:-1:7])  # u_k = u_{k-1} on a gated step
    s = summarize(RunResult(tr, tr, {}, 0))
    ep = s["loops"]["perception"]["episodes"][1]
    assert ep["gated"] == ep["held"] == int(want[1].sum()) and ep["faults"] == 0
    assert ep["perception_error"]["acted_max"] == pytest.approx(0.0, abs=1e-12)
    assert s["loops"]["perception"]["aggregate"]["gated"] == int(want.sum())


def test_without_the_gate_the_same_misreadings_are_acted_on():
    tr = simulate(_experiment(["perception.gate=null"]), episodes=3, keep_dense=False)
    assert not tr.gated.any() and not tr.held.any()
    err = np.linalg.norm(tr.x_hat - tr.r, axis=-1)
    acted = ~tr.fault
    assert err[acted].max() == pytest.approx(0.5 * np.sqrt(2))  # some misreading was acted on


def test_a_misreading_within_the_slack_passes():
    exp = Experiment.from_config(load_config(None, ["simulation.horizon=40", "perception.gate=0.04"]),
                                 estimator=_Misreads(offset=0.02))  # 28 mm < 40 mm
    exp.__dict__["renderer"] = _PoseImages()
    tr = simulate(exp, episodes=2, keep_dense=False)
    assert not tr.gated.any()


def test_no_gate_for_a_state_estimator_or_a_plant_without_a_bound():
    class _StateMisreads(_Misreads):
        needs_images = False

        def estimate(self, pose):
            return super().estimate(pose)

    tr = simulate(load_config(None, ["simulation.horizon=20"]), _StateMisreads(), episodes=2, keep_dense=False)
    assert not tr.gated.any()  # the gate checks image readings only
    lti = _experiment(["plant.kind=lti", "plant.A=[[-1, 0], [0, -1]]", "plant.B=[[1, 0], [0, 1]]",
                       "simulation.horizon=20"])
    tr = simulate(lti, episodes=2, keep_dense=False)
    assert lti.loop.plant.displacement_bound(np.zeros((2, 2)), np.zeros((2, 2)), 0.05) is None
    assert not tr.gated.any()


def test_a_negative_gate_is_bad_input():
    from percopt_cli.core.errors import ConfigError

    with pytest.raises(ConfigError, match="perception.gate"):
        load_config(None, ["perception.gate=-0.01"])


_LAG = '''
import numpy as np


class Lag:
    """x' = u - x, r = x: the position moves (1 - exp(-tau)) |u - r| in tau, exactly."""

    n, m = 2, 2

    def f(self, x, u, t):
        return u - x

    def h(self, u, t):
        return np.array(u, dtype=float)

    def H(self, t):
        return np.eye(2)


class BoundedLag(Lag):
    def displacement_bound(self, r, u, tau):
        return (1 - np.exp(-tau)) * np.linalg.norm(u - r, axis=-1)


def lag():
    return Lag()


def bounded_lag():
    return BoundedLag()
'''


@pytest.mark.parametrize("factory, gated", [("lag", False), ("bounded_lag", True)])
def test_a_python_plant_is_gated_only_when_it_gives_a_displacement_bound(tmp_path, monkeypatch, factory, gated):
    (tmp_path / "lag_plants.py").write_text(_LAG)
    monkeypatch.syspath_prepend(str(tmp_path))
    exp = _experiment(["plant.kind=python", f"plant.factory=lag_plants:{factory}", "cost.barrier=false"])
    tr = simulate(exp, episodes=2, keep_dense=False)
    want = np.zeros((2, 41), dtype=bool)
    if gated:
        want[1, 3::7] = want[1, 4::7] = True
    np.testing.assert_array_equal(tr.gated, want)


def test_a_python_plants_displacement_bound_of_the_wrong_shape_is_bad_input(tmp_path, monkeypatch):
    from percopt_cli.core.errors import ConfigError

    (tmp_path / "lag_plants_wrong.py").write_text(_LAG + '''

class WrongBound(Lag):
    def displacement_bound(self, r, u, tau):
        return 0.1


def wrong_bound():
    return WrongBound()
''')
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ConfigError, match=r"displacement_bound\(r, u, tau\) returned shape \[\]; expected \[3\]"):
        Experiment.from_config(load_config(None, ["plant.kind=python", "plant.factory=lag_plants_wrong:wrong_bound",
                                                  "cost.barrier=false"]))


class _Stuck:
    """An image estimator that reads episode 1 inside the first obstacle from sample 5 on (outside F_k: a fault)."""

    needs_images = True

    def __init__(self, inside) -> None:
        self.k = 0
        self.inside = np.asarray(inside, dtype=np.float64)

    def estimate(self, frames):
        x = np.asarray(frames, dtype=np.float64)[:, :2].copy()
        if self.k >= 5:
            x[1] = self.inside
        self.k += 1
        return x


def _stuck(overrides):
    cfg = load_config(None, ["simulation.horizon=30", "perception.gate=null", *overrides])
    inside = cfg.scene.obstacles[0].center
    exp = Experiment.from_config(cfg, estimator=_Stuck(inside))
    exp.__dict__["renderer"] = _PoseImages()
    return exp


def test_without_max_held_an_estimate_outside_f_deadlocks_the_step():
    tr = simulate(_stuck([]), episodes=2, keep_dense=False)
    assert tr.fault[1, 5:].all() and not tr.fault[0].any()
    np.testing.assert_array_equal(tr.u[1, 5:], np.broadcast_to(tr.u[1, 4], tr.u[1, 5:].shape))  # never moves again


@pytest.mark.parametrize("H", [0, 2])
def test_max_held_bounds_the_holds_and_steps_from_the_prediction(H):
    from percopt_cli.control.bounds.region import longest_runs
    from percopt_cli.control.controller import step

    exp = _stuck([f"perception.max_held={H}"])
    tr = simulate(exp, episodes=2, keep_dense=False)
    assert longest_runs(tr.held).max() == H  # never more than H holds in a row
    assert not tr.held[0].any() and not tr.predicted[0].any()
    pred = np.flatnonzero(tr.predicted[1])
    assert pred.size and pred[0] == 5 + H and np.all(np.diff(pred) == H + 1)
    loop = exp.loop
    for k in pred:  # the predicted step is Algorithm 1's from x_hat = h(u_k-1) = u_k-1 (the unicycle), independently
        u_prev, t = tr.u[1, k - 1][None], k * loop.tau
        _, a, b = loop.free_space(u_prev, t)
        u_k, fault = step(u_prev, u_prev, k, loop.cost, loop.uc, loop.eta, r_d=loop.schedule.target(tr.waypoint[1, k:k + 1]),
                          a=a, b=b, H=np.eye(2))
        assert not fault[0]
        np.testing.assert_allclose(tr.u[1, k], u_k[0], rtol=0, atol=1e-12)
    assert np.linalg.norm(tr.u[1, -1] - tr.u[1, 5]) > 1e-3  # the input keeps moving: no deadlock


@pytest.mark.parametrize("value, message", [("-1", "must be >= 0"), ("1.5", "whole number"), ("abc", "whole number"),
                                            ("true", "whole number")])
def test_max_held_bad_input_one_line_exit_2(tmp_path, value, message):
    from typer.testing import CliRunner

    from percopt_cli.cli.main import app

    cfg = tmp_path / "c.yaml"
    cfg.write_text("perception: {kind: exact}\n")
    res = CliRunner().invoke(app, ["config", "show", str(cfg), "--set", f"perception.max_held={value}"])
    assert res.exit_code == 2, res.output
    errors = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "perception.max_held" in errors[0] and message in errors[0], res.output
    assert "Traceback" not in res.output

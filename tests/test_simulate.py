"""The closed loop: references, safety on the default scene, determinism, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from percopt_cli.core.config import load_config
from percopt_cli.core.errors import ConfigError, SimulationError
from percopt_cli.perception.estimators import ExactEstimator
from percopt_cli.runs.experiment import Experiment, make_estimator, streams
from percopt_cli.runs.simulate import run_experiment, simulate


def test_rk4_and_scipy_agree_on_the_default_scene():
    cfg = load_config(None)
    a = simulate(cfg, ExactEstimator(), episodes=1, keep_dense=False)
    b = simulate(load_config(None, ["simulation.integrator=scipy"]), ExactEstimator(), episodes=1, keep_dense=False)
    assert np.abs(a.x - b.x).max() < 1e-6
    assert np.abs(a.u - b.u).max() < 1e-6


def test_default_scene_tracks_every_waypoint_and_never_enters_an_obstacle():
    cfg = load_config(None)
    tr = simulate(cfg, ExactEstimator(), episodes=6)
    assert tr.status == ("ok",) * 6
    assert not tr.fault.any() and tr.optimum_ok.all()
    assert tr.clearance.min() > 0.0  # the true vehicle centre never enters an obstacle
    wp = np.asarray(cfg.scene.waypoints)
    period = int(round(cfg.controller.schedule.period / cfg.simulation.tau))
    for j in range(len(wp)):
        k_end = min((j + 1) * period - 1, tr.samples - 1)
        assert np.all(tr.waypoint[:, k_end] == j)
        assert np.all(np.linalg.norm(tr.r[:, k_end] - wp[j], axis=1) < 0.03)
    # Bookkeeping: z and r_err are what their definitions say.
    np.testing.assert_allclose(tr.r_err, np.linalg.norm(tr.r - tr.r_star, axis=2))
    np.testing.assert_allclose(tr.z_norm, np.sqrt(tr.r_err**2 + np.sum((tr.u - tr.u_star) ** 2, axis=2)))
    assert tr.dense_x.shape == (6, cfg.simulation.horizon * cfg.simulation.substeps + 1, 3)
    np.testing.assert_array_equal(tr.dense_x[:, :: cfg.simulation.substeps], tr.x)


def test_without_obstacles_the_loop_converges_to_each_waypoint():
    cfg = load_config(None, ["scene.obstacles=[]"])
    tr = simulate(cfg, ExactEstimator(), episodes=2, keep_dense=False)
    wp = np.asarray(cfg.scene.waypoints)
    np.testing.assert_allclose(tr.r_star, wp[tr.waypoint], atol=1e-9)  # unconstrained optimum: r* = r_d
    for j in range(len(wp)):
        k_end = (j + 1) * 120 - 1
        assert np.all(np.linalg.norm(tr.r[:, k_end] - wp[j], axis=1) < 5e-3)


def test_same_seed_gives_identical_arrays():
    cfg = load_config(None, ["simulation.horizon=40", "perception.kind=noisy", "perception.noise=0.01"])
    a = simulate(cfg, make_estimator(cfg), episodes=3)
    b = simulate(cfg, make_estimator(cfg), episodes=3)
    for name in ("x", "u", "x_hat", "u_star", "z_norm", "halfplanes", "dense_x"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    c = simulate(cfg.model_copy(update={"seed": 1}), make_estimator(cfg.model_copy(update={"seed": 1})), episodes=3)
    assert not np.array_equal(a.x0, c.x0)


def test_initial_conditions_start_exactly_at_the_start():
    cfg = load_config(None)
    x0 = Experiment.from_config(cfg).loop.initial_conditions(50, np.random.default_rng(streams(cfg)[0]))
    np.testing.assert_array_equal(x0[0], cfg.scene.start)
    assert np.all(np.linalg.norm(x0[:, :2] - x0[0, :2], axis=1) <= cfg.simulation.start_spread[0] + 1e-12)
    assert np.all(np.abs(x0[:, 2]) <= cfg.simulation.start_spread[1])


def test_zero_order_hold_in_the_loop_on_an_lti_plant():
    A = [[-1.0, 0.3], [0.0, -2.0]]
    B = [[1.0, 0.0], [0.0, 2.0]]
    cfg = load_config(None, [f"plant.A={A}", f"plant.B={B}", "plant.kind=lti", "simulation.integrator=scipy",
                             "simulation.horizon=30", "cost.barrier=false", "controller.Uc.lower=[-2, -2]",
                             "controller.Uc.upper=[2, 2]"])
    tr = simulate(cfg, ExactEstimator(), episodes=2, keep_dense=False)
    tau = cfg.simulation.tau
    An, Bn = np.array(A), np.array(B)
    Phi = expm(An * tau)
    Gam = np.linalg.solve(An, (Phi - np.eye(2)) @ Bn)
    pred = tr.x[:, :-1] @ Phi.T + tr.u[:, :-1] @ Gam.T
    np.testing.assert_allclose(tr.x[:, 1:], pred, atol=1e-10)
    # The optimum is the steady state of u*: H = -A^-1 B maps it to the waypoint.
    r_d = np.asarray(cfg.scene.waypoints)[tr.waypoint]
    np.testing.assert_allclose(tr.r_star, r_d, atol=1e-9)


def test_an_episode_that_leaves_the_workspace_stops_and_the_others_go_on():
    # A slow stabilizer, an eastward drift and u_-1 near the east wall: episode 1 starts at the wall.
    cfg = load_config(None, ["simulation.horizon=20", "plant.disturbance.kind=constant", "plant.kappa=0.5",
                             "plant.disturbance.amplitude=[0.5, 0.0]", "controller.u0=[0.9, 0.0]"])
    x0 = np.array([[-0.87, -0.14, 0.0], [0.97, 0.0, 0.0]])
    tr = simulate(cfg, ExactEstimator(), x0=x0, keep_dense=False)
    assert tr.status[0] == "ok"
    assert tr.status[1].startswith("left workspace")
    k = int(np.argmin(tr.alive[1]))
    assert k > 0 and not tr.alive[1, k:].any() and tr.alive[0].all()
    assert np.all(tr.x[1, k:] == tr.x[1, k - 1])


def test_run_experiment_pairs_the_oracle_with_the_same_initial_conditions():
    cfg = load_config(None, ["simulation.horizon=10", "perception.kind=noisy", "perception.noise=0.02"])
    run = run_experiment(cfg, make_estimator(cfg), episodes=3)
    np.testing.assert_array_equal(run.perception.x0, run.oracle.x0)
    np.testing.assert_array_equal(run.oracle.x_hat, run.oracle.r)
    assert np.all(np.linalg.norm(run.perception.x_hat - run.perception.r, axis=2) <= 0.02 + 1e-12)
    assert run.oracle.label == "oracle" and run.seed == cfg.seed


@pytest.mark.parametrize(
    "override, needle",
    [
        ("simulation.tau=0", "simulation.tau"),
        ("controller.eta=-0.1", "controller.eta"),
        ("plant.kappa=0", "plant.kappa"),
        ("scene.start=[-0.33, -0.08, 0.0]", "inflated"),
        ("scene.start=[1.5, 0.0, 0.0]", "outside the workspace"),
        ("scene.waypoints=[]", "scene.waypoints"),
        ("scene.waypoints=[[0.32, -0.1]]", "inside obstacles[0]"),
        ("controller.Uc.lower=[0.5, 0.5]", "empty"),
    ],
)
def test_bad_config_values_raise_one_clear_line(override, needle):
    extra = ["controller.Uc.upper=[0.0, 0.0]"] if override.startswith("controller.Uc") else []
    with pytest.raises(ConfigError) as exc:
        load_config(None, [override] + extra)
    assert any(needle in p for p in exc.value.problems), exc.value.problems


@pytest.mark.parametrize(
    "overrides, needle",
    [
        (["plant.A=[[1, 0], [0, -1]]", "plant.B=[[1, 0], [0, 1]]"], "Hurwitz"),
        (["plant.A=[[-1, 0], [0, -1]]", "plant.B=[[1, 0]]"], "B must have 2 rows"),
        (["plant.A=[[-1, 0, 0], [0, -1, 0], [0, 0, -1]]", "plant.B=[[1], [0], [0]]"], "C (2 x 3) is required"),
        (["plant.A=[[-1, 0], [0, -1]]", "plant.B=[[1, 0], [0, 1]]", "plant.C=[[1, 0]]"], "C must be 2 x 2"),
    ],
)
def test_bad_lti_plants_raise(overrides, needle):
    with pytest.raises(ConfigError) as exc:
        load_config(None, ["plant.kind=lti"] + overrides)
    assert any(needle in p for p in exc.value.problems), exc.value.problems


def test_input_set_must_contain_the_start_input():
    cfg = load_config(None, ["controller.Uc.lower=[0.0, 0.0]", "controller.Uc.upper=[1.0, 1.0]"])
    with pytest.raises(SimulationError) as exc:
        simulate(cfg, ExactEstimator(), episodes=1)
    assert len(exc.value.problems) == 1 and "does not contain the start input" in exc.value.problems[0]


def test_wrong_input_lengths_raise():
    cfg = load_config(None, ["controller.u0=[0.1, 0.2, 0.3]"])
    with pytest.raises(SimulationError, match="controller.u0: has 3 entries"):
        simulate(cfg, ExactEstimator(), episodes=1)
    cfg = load_config(None, ["plant.kind=lti", "plant.A=[[-1, 0], [0, -1]]", "plant.B=[[1], [1]]"])
    with pytest.raises(SimulationError, match="needs lower and upper"):
        simulate(cfg, ExactEstimator(), episodes=1)


def test_network_without_model_is_a_clear_error():
    cfg = load_config(None, ["perception.kind=network"])
    with pytest.raises(SimulationError, match="pass --model MODEL_DIR"):
        make_estimator(cfg)


class _CentroidFromImages:
    """An image-reading estimator for the test: the red centroid through the camera model."""

    needs_images = True

    def __init__(self, cfg):
        from percopt_cli.imaging.render import redness_centroid
        from percopt_cli.world.camera import Camera

        self._centroid = redness_centroid
        self.camera = Camera.from_config(cfg.camera)
        self.shapes = []

    def estimate(self, images):
        self.shapes.append(images.shape)
        return self.camera.pixel_to_world(self._centroid(images))


def test_image_estimator_sees_the_rendered_true_state():
    pytest.importorskip("percopt_cli.imaging.render")
    cfg = load_config(None, ["simulation.horizon=15", "render.difficulty=paper"])  # the paper's easy images
    est = _CentroidFromImages(cfg)
    tr = simulate(cfg, est, episodes=2, keep_images=1, keep_dense=False)
    assert est.shapes[0] == (2, cfg.camera.size, cfg.camera.size, 3) and len(est.shapes) == tr.samples
    assert tr.images.shape == (1, tr.samples, cfg.camera.size, cfg.camera.size, 3)
    # The centroid of a rendered 0.1 m square is within a pixel (2 m / 64) of the true centre.
    assert np.abs(tr.x_hat - tr.r).max() < cfg.camera.extent / cfg.camera.size


class _Doubtful:
    """Exact positions with a confidence: low for episode 1 on every third sample (a scripted estimator)."""

    needs_images = False

    def __init__(self) -> None:
        self.k = 0

    def estimate_with_confidence(self, obs):
        x = np.asarray(obs, dtype=np.float64)[:, :2].copy()
        conf = np.ones(x.shape[0])
        if self.k % 3 == 0:
            conf[1] = 0.1
            x[1] += 5.0  # a wild estimate: it must never be acted on
        self.k += 1
        return x, conf


def test_low_confidence_holds_the_step_and_counts_it_apart_from_faults():
    from percopt_cli.runs.report import summarize
    from percopt_cli.runs.simulate import RunResult

    cfg = load_config(None, ["simulation.horizon=30", "perception.reject_below=0.5"])
    tr = simulate(cfg, _Doubtful(), episodes=3, keep_dense=False)
    held = np.zeros((3, 31), dtype=bool)
    held[1, ::3] = True
    np.testing.assert_array_equal(tr.held, held)
    assert not tr.fault.any()  # the wild estimates were held, not faulted
    np.testing.assert_array_equal(tr.u[1, 3::3], tr.u[1, 2:-1:3])  # u_k = u_{k-1} on a held step
    assert not np.array_equal(tr.u[1, 2::3], tr.u[1, 1:-1:3])  # and the loop moves otherwise
    np.testing.assert_allclose(tr.confidence[1, ::3], 0.1)
    # Without the threshold the same estimator is acted on: the wild estimate is outside F_k (faults).
    free = simulate(load_config(None, ["simulation.horizon=30", "perception.reject_below=0"]), _Doubtful(), episodes=3,
                    keep_dense=False)
    assert not free.held.any() and free.fault[1, ::3].all()
    s = summarize(RunResult(tr, tr, {}, 0))
    ep = s["loops"]["perception"]["episodes"][1]
    assert ep["held"] == 11 and ep["faults"] == 0
    assert s["loops"]["perception"]["aggregate"]["held"] == 11
    assert ep["perception_error"]["acted_max"] == pytest.approx(0.0, abs=1e-12)  # never acted on a wild one
    assert ep["perception_error"]["max"] == pytest.approx(5.0 * np.sqrt(2))


def test_reject_below_auto_takes_the_estimators_calibrated_threshold_and_refuses_one_without():
    class Calibrated(_Doubtful):
        calibrated_reject_below = 0.5

    cfg = load_config(None, ["simulation.horizon=30", "perception.reject_below=auto"])
    auto = simulate(cfg, Calibrated(), episodes=3, keep_dense=False)
    given = simulate(load_config(None, ["simulation.horizon=30", "perception.reject_below=0.5"]), _Doubtful(),
                     episodes=3, keep_dense=False)
    np.testing.assert_array_equal(auto.held, given.held)
    assert auto.held[1, ::3].all()
    np.testing.assert_array_equal(auto.u, given.u)
    with pytest.raises(ConfigError, match="perception.reject_below: auto needs a network model"):
        simulate(cfg, _Doubtful(), episodes=3, keep_dense=False)
    exact = simulate(cfg, episodes=2, keep_dense=False)  # no confidence: auto holds nothing
    assert not exact.held.any()


def test_reject_below_outside_the_unit_interval_is_bad_input():
    for v in ("-0.1", "1.5", "fast", ".nan"):
        with pytest.raises(ConfigError, match="perception.reject_below"):
            load_config(None, [f"perception.reject_below={v}"])

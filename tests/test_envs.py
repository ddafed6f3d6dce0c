"""The Gymnasium environments (percopt_cli/envs): Gymnasium's own checker, the loop's
trajectory reproduced step by step, the reward recomputed from ``info``, termination,
truncation, bad actions, and the vectorized env against the single one."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import percopt_cli as pc
import percopt_cli.envs  # noqa: F401 - registers the ids
from percopt_cli.envs import LoopEnv, LoopVectorEnv
from percopt_cli.runs.simulate import simulate

SHORT = ["simulation.horizon=12"]


@pytest.mark.slow
def test_both_ids_pass_gymnasiums_checker():
    check_env(gym.make("percopt/Roundabout-v0").unwrapped)
    env = gym.make("percopt/Loop-v0", config="paper", overrides=SHORT + ["perception.kind=centroid"],
                   observe_estimate=True, render_mode="rgb_array")
    check_env(env.unwrapped)
    obs, _ = env.reset(seed=3)
    assert obs["image"].dtype == np.uint8 and obs["image"].shape == (64, 64, 3)
    assert env.render().shape == (64, 64, 3)
    assert np.linalg.norm(obs["estimate"] - env.unwrapped.batch.state.x[0, :2]) < 0.05  # the centroid sees the car


def test_the_env_driven_by_algorithm_1s_inputs_reproduces_simulate():
    cfg = pc.load_config("roundabout", SHORT)
    exp = pc.experiment(cfg)
    x0 = exp.initial_conditions(3)[2:3]
    traj = simulate(exp, x0=x0)
    env = LoopEnv(exp)
    env.reset(seed=0, options={"x0": x0[0]})
    for k in range(cfg.simulation.horizon):
        _, reward, terminated, truncated, info = env.step(traj.u[0, k])
        np.testing.assert_allclose(info["x"], traj.x[0, k + 1], rtol=0, atol=1e-12)
        np.testing.assert_allclose(info["r_star"], traj.r_star[0, k], rtol=0, atol=1e-12)
        assert info["fault"] == traj.fault[0, k] and info["waypoint"] == traj.waypoint[0, k]
        # the reward, recomputed from info: -(phi + 1/2 |r - r_d|^2 - lambda_k sum log slack), phi = 0 here
        r, r_d = info["x"][:2], np.asarray(cfg.scene.waypoints[info["waypoint"]])
        lam = cfg.cost.lambda0 * np.exp(-cfg.cost.gamma * k)
        assert reward == pytest.approx(-(0.5 * np.sum((r - r_d) ** 2) - lam * np.sum(np.log(info["slack"]))),
                                       rel=1e-12, abs=1e-15)
        assert not terminated and truncated == (k + 1 == cfg.simulation.horizon)


def test_driving_into_the_parked_car_terminates_with_the_penalty():
    env = LoopEnv("roundabout", collision_penalty=50.0)
    env.reset(seed=0, options={"x0": [-0.87, -0.14, 0.0]})
    parked = np.array([-0.33, 0.0])  # a disc of radius 0.05, inflated by 0.05 + 0.02
    for _ in range(200):
        _, reward, terminated, truncated, info = env.step(parked)
        if terminated:
            break
    assert terminated and not truncated
    clearance = np.linalg.norm(info["x"][:2] - parked) - 0.05
    assert clearance < 0.07  # inside the inflated obstacle, as the controller sees it
    d = info["x"][:2] - np.asarray(env.experiment.config.scene.waypoints[info["waypoint"]])
    assert reward == pytest.approx(-(0.5 * d @ d + 50.0), rel=1e-12)
    assert np.min(info["slack"]) <= 0


@pytest.mark.parametrize("action, needle", [([1.5, 0.0], "outside U_c: U_c is the box lower [-1.0, -1.0], upper [1.0, 1.0]"),
                                            ([0.0], "shape [1]; expected [2]"),
                                            ([np.nan, 0.0], "not finite")])
def test_a_bad_action_is_a_value_error_naming_the_bound(action, needle):
    env = LoopEnv("roundabout", overrides=SHORT)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action: ") as err:
        env.step(np.asarray(action))
    assert needle in str(err.value)


def test_the_vector_env_steps_like_single_envs_and_autoresets():
    n = 3
    vec = gym.make_vec("percopt/Loop-v0", num_envs=n, vectorization_mode="vector_entry_point",
                       config="roundabout", overrides=["simulation.horizon=4"])
    assert isinstance(vec, LoopVectorEnv)
    singles = [LoopEnv(vec.experiment) for _ in range(n)]
    _, info = vec.reset(seed=5)
    for e, env in enumerate(singles):
        env.reset(options={"x0": info["x"][e]})
    rng = np.random.default_rng(0)
    for _k in range(4):
        u = rng.uniform(-0.3, 0.3, (n, 2)) + np.array([-0.6, -0.14])
        obs, reward, terminated, truncated, vinfo = vec.step(u)
        assert obs.shape == (n, 64, 64, 3) and obs.dtype == np.uint8
        for e, env in enumerate(singles):
            _, r, te, tr, sinfo = env.step(u[e])
            assert reward[e] == pytest.approx(r, rel=1e-12) and terminated[e] == te and truncated[e] == tr
            np.testing.assert_allclose(vinfo["x"][e], sinfo["x"], rtol=0, atol=1e-12)
            np.testing.assert_allclose(vinfo["slack"][e], sinfo["slack"], rtol=0, atol=1e-12)
    assert truncated.all()
    _, reward, terminated, truncated, vinfo = vec.step(np.zeros((n, 2)))  # NEXT_STEP autoreset
    assert np.all(reward == 0) and not vinfo["_x"].any() and np.all(vinfo["k"] == 0)


def test_the_vector_env_renders_all_sub_envs_in_one_call(monkeypatch):
    vec = LoopVectorEnv(5, "roundabout", overrides=SHORT)
    calls = []
    real = vec.batch.renderer.render
    monkeypatch.setattr(vec.batch, "renderer", type("R", (), {"render": lambda self, p, rng: calls.append(len(p))
                                                              or real(p, rng)})())
    vec.reset(seed=0)
    vec.step(np.tile([-0.6, -0.14], (5, 1)))
    assert calls == [5, 5]

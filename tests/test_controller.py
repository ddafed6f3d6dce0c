"""U_c projections (property tests), Algorithm 1's step and the waypoint schedule."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from percopt_cli.control.controller import Box, Polygon, WaypointSchedule, step
from percopt_cli.control.costs import Cost, Psi, ZeroPhi

BOX = Box(lower=np.array([-1.0, -0.5]), upper=np.array([0.8, 1.0]))
POLY = Polygon(vertices=np.array([[0.0, -1.0], [1.0, 0.0], [0.5, 1.0], [-0.7, 0.6], [-1.0, -0.4]]))
points = st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3)), min_size=1, max_size=8).map(np.array)
SETTINGS = settings(max_examples=60, derandomize=True, deadline=None)


@SETTINGS
@given(points)
def test_projection_is_feasible_and_idempotent(p):
    for uc in (BOX, POLY):
        q = uc.project(p)
        assert np.all(uc.contains(q, tol=1e-12))
        np.testing.assert_allclose(uc.project(q), q, atol=1e-12)


@SETTINGS
@given(points, points)
def test_projection_is_nonexpansive(p, q):
    n = min(len(p), len(q))
    p, q = p[:n], q[:n]
    for uc in (BOX, POLY):
        d_proj = np.linalg.norm(uc.project(p) - uc.project(q), axis=1)
        assert np.all(d_proj <= np.linalg.norm(p - q, axis=1) + 1e-12)


def test_polygon_projection_matches_a_constrained_solver():
    G, g = POLY.halfspaces()
    rng = np.random.default_rng(0)
    for p in rng.uniform(-2, 2, size=(10, 2)):
        ref = minimize(lambda u, p=p: np.sum((u - p) ** 2), x0=np.zeros(2), method="SLSQP",
                       constraints=[{"type": "ineq", "fun": lambda u: g - G @ u}], options={"ftol": 1e-14})
        np.testing.assert_allclose(POLY.project(p[None])[0], ref.x, atol=1e-6)


def _setup():
    cost = Cost(phi=ZeroPhi(m=2), psi=Psi(), lambda0=0.5, gamma=0.1)
    a = np.array([[[1.0, 0.0]], [[1.0, 0.0]]])
    b = np.array([[0.5], [0.5]])
    return cost, a, b


def test_step_is_the_projected_gradient_update():
    cost, a, b = _setup()
    u_prev = np.array([[0.1, 0.2], [0.0, -0.3]])
    x_hat = np.array([[0.2, 0.1], [-0.1, 0.0]])
    r_d = np.array([[0.4, 0.4], [0.0, 0.0]])
    lam = 0.5 * np.exp(-0.1 * 3)
    u, fault = step(u_prev, x_hat, 3, cost, BOX, 0.3, r_d=r_d, a=a, b=b, H=np.eye(2))
    grad = x_hat - r_d + lam * a[:, 0] / (b - np.einsum("nj,nj->n", a[:, 0], x_hat)[:, None])
    np.testing.assert_allclose(u, np.clip(u_prev - 0.3 * grad, BOX.lower, BOX.upper), atol=1e-15)
    assert not fault.any()


def test_step_is_skipped_where_the_barrier_is_undefined():
    cost, a, b = _setup()
    u_prev = np.array([[0.1, 0.2], [0.0, -0.3]])
    x_hat = np.array([[0.6, 0.1], [0.0, 0.0]])  # episode 0 is outside F
    u, fault = step(u_prev, x_hat, 0, cost, BOX, 0.3, r_d=np.zeros((2, 2)), a=a, b=b, H=np.eye(2))
    assert fault.tolist() == [True, False]
    np.testing.assert_array_equal(u[0], u_prev[0])
    assert np.all(np.isfinite(u))


def test_time_schedule_switches_every_period():
    s = WaypointSchedule(waypoints=np.zeros((3, 2)), kind="time", period=6.0)
    idx = np.zeros(2, dtype=np.int64)
    got = [int(s.update(idx, k * 0.05, np.zeros((2, 2)))[0]) for k in (0, 119, 120, 240, 1000)]
    assert got == [0, 0, 1, 2, 2]


def test_arrival_schedule_advances_within_radius():
    wp = np.array([[0.0, 0.0], [1.0, 0.0]])
    s = WaypointSchedule(waypoints=wp, kind="arrival", radius=0.1)
    idx = s.update(np.array([0, 0, 1]), 0.0, np.array([[0.05, 0.0], [0.5, 0.0], [1.0, 0.0]]))
    assert idx.tolist() == [1, 0, 1]

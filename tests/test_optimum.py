"""The optimum: KKT conditions, an independent solver, phase I."""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize

from percopt_cli.control.controller import Box
from percopt_cli.control.costs import Cost, Psi, QuadraticPhi, ZeroPhi
from percopt_cli.control.optimum import build_problem, phase_one, solve_optimum


def _random_problem(rng, n=6, k=5, lambda0=0.01, phi=None, H=None, c=None):
    """Half-planes around the origin, waypoints scattered so some constraints bind."""
    M = 4
    ang = rng.uniform(-np.pi, np.pi, (n, M))
    a = np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    b = rng.uniform(0.1, 0.4, (n, M))
    r_d = rng.uniform(-0.8, 0.8, (n, 2))
    H = np.eye(2) if H is None else H
    c = np.zeros(2) if c is None else c
    cost = Cost(phi=phi or ZeroPhi(m=H.shape[1]), psi=Psi(), lambda0=lambda0, gamma=0.5)
    box = Box(lower=np.array([-0.3, -0.3]), upper=np.array([0.25, 0.3]))
    G, g = box.halfspaces()
    return cost, build_problem(cost, k, r_d, a, b, H, c, G, g), (r_d, a, b, H, c, box)


def test_solution_satisfies_kkt_conditions():
    rng = np.random.default_rng(0)
    cost, prob, (r_d, a, b, H, c, box) = _random_problem(rng, n=20, lambda0=0.0)  # lambda = 0: hard constraints
    u, ok = solve_optimum(prob, [np.zeros((20, 2))])
    assert ok.all()
    s = prob.g - np.einsum("nmd,nd->nm", prob.G, u)
    assert np.all(s >= -1e-12)  # primal feasibility
    # Multipliers from the active set by nonnegative least squares on the stationarity condition.
    from scipy.optimize import nnls
    for e in range(20):
        grad = prob.Q[e] @ u[e] + prob.q[e]
        active = s[e] < 1e-7
        if not active.any():
            assert np.linalg.norm(grad) < 1e-9
            continue
        nu, res = nnls(prob.G[e][active].T, -grad)
        assert res < 1e-8, (e, res)  # stationarity with nu >= 0
        assert np.all(nu * s[e][active] < 1e-8)  # complementary slackness


def test_solution_matches_scipy_on_the_barrier_objective():
    rng = np.random.default_rng(1)
    phi = QuadraticPhi(weight=0.3, target=np.array([0.1, -0.2]))
    cost, prob, (r_d, a, b, H, c, box) = _random_problem(rng, n=8, lambda0=0.05, phi=phi)
    lam = float(cost.lam(5))
    u, ok = solve_optimum(prob, [np.zeros((8, 2))])
    assert ok.all()
    for e in range(8):
        def f(v, e=e):
            s = b[e] - a[e] @ v
            if np.any(s <= 0):
                return 1e10
            return phi.value(v[None])[0] + 0.5 * np.sum((v - r_d[e]) ** 2) - lam * np.log(s).sum()
        ref = minimize(f, np.zeros(2), method="SLSQP", bounds=list(zip(box.lower, box.upper)),
                       options={"ftol": 1e-15, "maxiter": 500})
        assert f(u[e]) <= ref.fun + 1e-10
        np.testing.assert_allclose(u[e], ref.x, atol=1e-5)


def test_lti_sensitivity_is_used():
    rng = np.random.default_rng(2)
    H = np.array([[1.5, 0.2], [-0.3, 0.8]])
    c = np.array([0.05, -0.02])
    cost, prob, (r_d, a, b, H, c, box) = _random_problem(rng, n=5, lambda0=0.0, H=H, c=c)
    u, ok = solve_optimum(prob, [np.zeros((5, 2))])
    for e in range(5):
        cons = [{"type": "ineq", "fun": lambda v, e=e: b[e] - a[e] @ (H @ v + c)}]
        ref = minimize(lambda v, e=e: 0.5 * np.sum((H @ v + c - r_d[e]) ** 2), np.zeros(2), method="SLSQP",
                       bounds=list(zip(box.lower, box.upper)), constraints=cons, options={"ftol": 1e-15})
        np.testing.assert_allclose(u[e], ref.x, atol=1e-6)


def test_phase_one_finds_interior_points_or_reports_infeasible():
    G = np.array([[[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]] * 2)
    g = np.array([[1.0, 1.0, 1.0, 1.0], [-0.5, 0.2, 1.0, 1.0]])  # second: x <= -0.5 and x >= -0.2: empty
    z, feasible = phase_one(G, g, np.array([[5.0, 5.0], [0.0, 0.0]]))
    assert feasible.tolist() == [True, False]
    assert np.all(g[0] - G[0] @ z[0] > 0)


def test_infeasible_start_falls_back_to_phase_one():
    rng = np.random.default_rng(3)
    cost, prob, _ = _random_problem(rng, n=4, lambda0=0.01)
    bad = np.full((4, 2), 10.0)  # outside every box
    u1, ok1 = solve_optimum(prob, [bad])
    u2, ok2 = solve_optimum(prob, [np.zeros((4, 2))])
    assert ok1.all() and ok2.all()
    np.testing.assert_allclose(u1, u2, atol=1e-9)

"""Costs: values, analytic gradients and Hessians against finite differences."""

from __future__ import annotations

import numpy as np

from percopt_cli.control.costs import Psi, QuadraticPhi, barrier_weight, make_cost
from percopt_cli.core.config import load_config


def _problem(rng, n=5, m=4):
    r = rng.normal(size=(n, 2)) * 0.1
    a = rng.normal(size=(n, m, 2))
    a /= np.linalg.norm(a, axis=2, keepdims=True)
    b = np.einsum("nmj,nj->nm", a, r) + rng.uniform(0.05, 0.5, size=(n, m))  # r strictly inside
    r_d = rng.normal(size=(n, 2))
    lam = rng.uniform(0.01, 1.0, size=n)
    return r, r_d, lam, a, b


def test_barrier_weight_is_lambda0_exp_minus_gamma_k():
    np.testing.assert_allclose(barrier_weight(np.arange(3), 2.0, 0.1), 2.0 * np.exp(-0.1 * np.arange(3)))


def test_psi_value_matches_definition():
    r, r_d, lam, a, b = _problem(np.random.default_rng(0))
    s = b - np.einsum("nmj,nj->nm", a, r)
    ref = 0.5 * np.sum((r - r_d) ** 2, axis=1) - lam * np.log(s).sum(axis=1)
    np.testing.assert_allclose(Psi().value(r, r_d, lam, a, b), ref, rtol=1e-14)


def test_psi_gradient_and_hessian_match_finite_differences():
    r, r_d, lam, a, b = _problem(np.random.default_rng(1))
    psi = Psi()
    g = psi.grad(r, r_d, lam, a, b)
    Hm = psi.hess(r, r_d, lam, a, b)
    h = 1e-6
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        fd = (psi.value(r + e, r_d, lam, a, b) - psi.value(r - e, r_d, lam, a, b)) / (2 * h)
        np.testing.assert_allclose(g[:, j], fd, rtol=1e-6, atol=1e-7)
        fd_g = (psi.grad(r + e, r_d, lam, a, b) - psi.grad(r - e, r_d, lam, a, b)) / (2 * h)
        np.testing.assert_allclose(Hm[:, :, j], fd_g, rtol=1e-5, atol=1e-6)


def test_psi_undefined_outside_free_space():
    r, r_d, lam, a, b = _problem(np.random.default_rng(2), n=3)
    b = b.copy()
    b[1, 0] = a[1, 0] @ r[1] - 1e-3  # r[1] violates one half-plane
    psi = Psi()
    assert list(psi.defined(r, a, b)) == [True, False, True]
    v = psi.value(r, r_d, lam, a, b)
    assert np.isinf(v[1]) and np.all(np.isfinite(v[[0, 2]]))
    assert np.all(np.isnan(psi.grad(r, r_d, lam, a, b)[1]))
    # Without the barrier the cost is the plain tracking term everywhere.
    np.testing.assert_allclose(Psi(barrier=False).value(r, r_d, lam, a, b), 0.5 * np.sum((r - r_d) ** 2, axis=1))


def test_quadratic_phi_gradient_and_hessian():
    phi = QuadraticPhi(weight=0.7, target=np.array([0.2, -0.1]))
    u = np.random.default_rng(3).normal(size=(4, 2))
    h = 1e-6
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        np.testing.assert_allclose(phi.grad(u)[:, j], (phi.value(u + e) - phi.value(u - e)) / (2 * h), atol=1e-8)
    np.testing.assert_allclose(phi.hess(u), np.broadcast_to(0.7 * np.eye(2), (4, 2, 2)))
    Q, q = phi.quadratic()
    np.testing.assert_allclose(0.5 * np.einsum("ni,ij,nj->n", u, Q, u) + u @ q + 0.5 * 0.7 * 0.05, phi.value(u))


def test_make_cost_reads_the_section():
    cfg = load_config(None, ["cost.phi.kind=quadratic", "cost.phi.weight=2.0", "cost.lambda0=0.5", "cost.gamma=0.2"])
    cost = make_cost(cfg.cost, 2)
    assert cost.phi.weight == 2.0 and np.allclose(cost.phi.target, 0.0)
    np.testing.assert_allclose(cost.lam(3), 0.5 * np.exp(-0.6))


def _map_units_step(u_prev, x_hat, k, lam0, gamma, s, eta, r_d, a, b, lo, hi):
    """Algorithm 1's step computed the long way in map units (every length times ``s``), back in metres.

    An independent computation: psi in map units, ``1/2 |r' - r_d'|^2 - lambda_k sum log(b' - a^T r')``,
    its gradient written out here, the box ``U_c`` scaled, the step taken there."""
    r, rd, bb, u = s * x_hat, s * r_d, s * b, s * u_prev
    slack = bb - np.einsum("nmj,nj->nm", a, r)
    lam = lam0 * np.exp(-gamma * k)
    grad = (r - rd) + lam * np.einsum("nmj,nm->nj", a, 1.0 / slack)
    return np.clip(u - eta * grad, s * lo, s * hi) / s


def test_cost_units_state_the_problem_in_map_units():
    from percopt_cli.control.controller import Box, step

    rng = np.random.default_rng(5)
    r, r_d, _, a, b = _problem(rng, n=6, m=3)
    u_prev = r + 0.05 * rng.normal(size=r.shape)
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    for s in (1.0, 32.0, 0.25):
        cfg = load_config(None, ["cost.lambda0=1.0", "cost.gamma=0.1", f"cost.units={s}"])
        cost = make_cost(cfg.cost, 2)
        assert cost.units == s and cost.lambda0 == 1.0 / s**2
        u, fault = step(u_prev, r, 3, cost, Box(lo, hi), 0.05, r_d=r_d, a=a, b=b, H=np.eye(2))
        assert not fault.any()
        want = _map_units_step(u_prev, r, 3, 1.0, 0.1, s, 0.05, r_d, a, b, lo, hi)
        np.testing.assert_allclose(u, want, rtol=1e-12, atol=1e-14)
    # The units matter: the barrier's pull differs between metres and pixels.
    assert not np.allclose(_map_units_step(u_prev, r, 3, 1.0, 0.1, 1.0, 0.05, r_d, a, b, lo, hi),
                           _map_units_step(u_prev, r, 3, 1.0, 0.1, 32.0, 0.05, r_d, a, b, lo, hi))


def test_the_optimum_in_map_units_is_the_metre_optimum_scaled():
    from scipy.optimize import minimize

    from percopt_cli.control.optimum import build_problem, solve_optimum

    rng = np.random.default_rng(6)
    r, r_d, _, a, b = _problem(rng, n=3, m=3)
    s, lam0 = 32.0, 1.0
    cost = make_cost(load_config(None, [f"cost.lambda0={lam0}", "cost.gamma=0.0", f"cost.units={s}"]).cost, 2)
    G, g = np.vstack([np.eye(2), -np.eye(2)]), np.full(4, 5.0)
    prob = build_problem(cost, 0, r_d, a, b, np.eye(2), np.zeros(2), G, g)
    u_star, ok = solve_optimum(prob, [r])
    assert ok.all()
    for e in range(3):  # the reference: scipy on psi written in map units, the minimiser scaled back
        def f(up, e=e):
            sl = s * b[e] - a[e] @ up
            return np.inf if np.any(sl <= 0) else 0.5 * np.sum((up - s * r_d[e]) ** 2) - lam0 * np.log(sl).sum()
        ref = minimize(f, s * r[e], method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-14, "maxiter": 20000}).x
        np.testing.assert_allclose(u_star[e], ref / s, atol=1e-7)


def test_cost_units_must_be_positive_and_finite():
    import pytest

    from percopt_cli.core.errors import ConfigError

    for bad in ("0", "-2", ".inf"):
        with pytest.raises(ConfigError) as exc:
            load_config(None, [f"cost.units={bad}"])
        assert len(exc.value.problems) == 1 and "cost.units" in exc.value.problems[0]

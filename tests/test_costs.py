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

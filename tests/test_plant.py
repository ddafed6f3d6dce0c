"""Plants and integrators against closed forms and an independent ODE solve."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from percopt_cli.control.plant import LTI, Disturbance, Unicycle, make_plant, rk4_interval, scipy_interval
from percopt_cli.core.config import load_config


class _ConstantVW:
    """The bare unicycle under constant (v, omega): a plant for the integrators."""

    def __init__(self, v, omega):
        self.v, self.omega = v, omega

    def f(self, x, u, t):
        return Unicycle.kinematics(x, np.full(x.shape[0], self.v), np.full(x.shape[0], self.omega))


def _arc(x0, v, w, t):
    a0, b0, th0 = x0
    return np.array([a0 + v / w * (np.sin(th0 + w * t) - np.sin(th0)),
                     b0 - v / w * (np.cos(th0 + w * t) - np.cos(th0)), th0 + w * t])


@pytest.mark.parametrize("integrator", [rk4_interval, scipy_interval])
def test_unicycle_constant_v_w_matches_closed_form_arc(integrator):
    x0 = np.array([[0.1, -0.2, 0.7]])
    plant = _ConstantVW(0.3, 1.3)
    x = x0.copy()
    for k in range(20):  # 20 intervals of 0.05 s
        x, _ = integrator(plant, x, np.zeros((1, 2)), 0.05 * k, 0.05, 8)
    np.testing.assert_allclose(x[0], _arc(x0[0], 0.3, 1.3, 1.0), atol=1e-9)


def test_stabilized_error_dynamics_reproduced():
    """xi' = -kappa xi cos^2 phi, phi' = -kappa (phi + sin phi) along the closed-loop unicycle."""
    kappa = 2.5
    plant = Unicycle(kappa=kappa)
    u = np.array([[0.4, 0.3]])
    x0 = np.array([[-0.2, -0.1, 2.0]])
    d = u[0] - x0[0, :2]
    xi0 = np.hypot(*d)
    phi0 = np.arctan2(d[1], d[0]) - x0[0, 2]
    phi0 = np.pi - np.mod(np.pi - phi0, 2 * np.pi)
    T = 1.5
    ref = solve_ivp(lambda t, y: [-kappa * y[0] * np.cos(y[1]) ** 2, -kappa * (y[1] + np.sin(y[1]))],
                    (0, T), [xi0, phi0], rtol=1e-12, atol=1e-13, dense_output=True)
    x = x0.copy()
    for k in range(30):
        x, _ = rk4_interval(plant, x, u, 0.05 * k, 0.05, 20)
        d = u[0] - x[0, :2]
        xi = np.hypot(*d)
        phi = np.arctan2(d[1], d[0]) - x[0, 2]
        phi = np.pi - np.mod(np.pi - phi, 2 * np.pi)
        xi_ref, phi_ref = ref.sol(0.05 * (k + 1))
        assert abs(xi - xi_ref) < 1e-7
        assert abs(phi - phi_ref) < 1e-6


def test_stabilizer_is_zero_at_the_singular_point():
    v, w = Unicycle(kappa=3.0).stabilizer(np.array([[0.2, 0.1, 1.0]]), np.array([[0.2, 0.1]]))
    assert v[0] == 0.0 and w[0] == 0.0


def test_zero_order_hold_passes_the_same_input_to_every_evaluation():
    seen = []

    class Spy:
        def f(self, x, u, t):
            seen.append(u.copy())
            return -x + u

    u = np.array([[0.3, -0.7]])
    rk4_interval(Spy(), np.zeros((1, 2)), u, 0.0, 0.1, 5)
    assert len(seen) == 20 and all(np.array_equal(s, u) for s in seen)


def test_lti_interval_matches_matrix_exponential():
    A = np.array([[-1.0, 0.5], [-0.3, -2.0]])
    B = np.array([[1.0, 0.0], [0.2, 1.0]])
    plant = LTI(A=A, B=B, E=np.zeros((2, 2)), C=np.eye(2))
    x0 = np.array([[0.5, -0.4], [0.0, 1.0]])
    u = np.array([[0.1, 0.2], [-1.0, 0.3]])
    tau = 0.2
    Phi = expm(A * tau)
    Gam = np.linalg.solve(A, (Phi - np.eye(2)) @ B)
    exact = x0 @ Phi.T + u @ Gam.T
    x_rk, _ = rk4_interval(plant, x0, u, 0.0, tau, 50)
    x_sp, _ = scipy_interval(plant, x0, u, 0.0, tau, 1)
    np.testing.assert_allclose(x_rk, exact, atol=1e-10)
    np.testing.assert_allclose(x_sp, exact, atol=1e-10)


def test_lti_steady_state_and_sensitivity():
    cfg = load_config(None, ["plant.kind=lti", "plant.A=[[-1, 0.2], [0, -3]]", "plant.B=[[2, 0], [1, 1]]",
                             "plant.C=[[1, 0], [1, 1]]"])
    plant = make_plant(cfg)
    u = np.array([[0.3, -0.2]])
    x_ss = plant.steady_state(u, 0.0)
    np.testing.assert_allclose(plant.f(x_ss, u, 0.0), 0.0, atol=1e-14)
    H, c = plant.output_map(0.0)
    np.testing.assert_allclose(plant.position(x_ss), u @ H.T + c, atol=1e-14)


def test_disturbance_shapes():
    d = Disturbance(kind="sinusoidal", amplitude=np.array([0.1, 0.2]), frequency=0.5, phase=0.3)
    np.testing.assert_allclose(d(0.7), np.array([0.1, 0.2]) * np.sin(2 * np.pi * 0.5 * 0.7 + 0.3))
    assert np.array_equal(Disturbance(kind="constant", amplitude=np.array([1.0, 2.0]))(5.0), [1.0, 2.0])
    dx = Unicycle(kappa=1.0, disturbance=Disturbance(kind="constant", amplitude=np.array([0.1, -0.1]))).f(
        np.array([[0.0, 0.0, 0.0]]), np.array([[0.0, 0.0]]), 0.0)
    np.testing.assert_allclose(dx, [[0.1, -0.1, 0.0]])

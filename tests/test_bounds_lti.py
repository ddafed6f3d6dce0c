"""The certificate against exact simulation (THEORY.md "How we checked it").

Random stable LTI plants ``x' = F x + B u + w(t)`` (``F`` Hurwitz) with the quadratic cost
``phi(u) + psi(x) = w_phi/2 |u|^2 + 1/2 |x - x_d,k|^2`` over a box ``U_c``. Every constant of
Theorem 1 is exact here, computed in this file independently of percopt:

* ``F^T P + P F = -I``, ``V = (x - h)^T P (x - h)``: ``d1 = lambda_min P``, ``d2 = lambda_max P``,
  ``d3 = 1 / lambda_max P``; with a sinusoidal ``w`` (``|w'| <= s``) half of the decay pays for
  it: ``d3 = 1 / (2 lambda_max P)``, ``sigma_w = 2 |P F^-1|^2 s^2``;
* ``h(u, w) = G u - F^-1 w``, ``G = -F^-1 B``: ``l_hu = |G|``, ``l_x = 1``, ``l_u = w_phi``,
  ``mu = w_phi + sigma_min(G)^2``;
* ``drift`` = the run's own ``max_k |u*_{k+1} - u*_k|``, ``eps`` the perception error's size,
  ``z0 = |z_0|``.

The sampled loop is integrated exactly: one matrix exponential of the system augmented with
the held input and the sinusoid's oscillator. ``u*_k`` is the box-constrained least-squares
solution (scipy ``lsq_linear``). The corrected and tight bounds must hold at every sample of
every trajectory; how often the printed bound fails is reported.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.linalg import expm, solve_continuous_lyapunov
from scipy.optimize import lsq_linear

from percopt_cli.control.bounds import BoundInputs, compute_report

REFS = ("ramp", "jump", "sine")
PERCEPTION = ("bias", "random")


def random_plant(rng: np.random.Generator, n: int, m: int):
    """A Hurwitz ``F`` (symmetric part with eigenvalues in [1, 3] plus a small skew) and a well-conditioned ``B``."""
    Qr, _ = np.linalg.qr(rng.standard_normal((n, n)))
    S = Qr @ np.diag(rng.uniform(1.0, 3.0, n)) @ Qr.T
    K = rng.standard_normal((n, n)) * 0.3
    F = -(S + (K - K.T) / 2)
    Ub, _ = np.linalg.qr(rng.standard_normal((n, n)))
    Vb, _ = np.linalg.qr(rng.standard_normal((m, m)))
    B = Ub[:, :m] @ np.diag(rng.uniform(1.0, 2.0, m)) @ Vb
    return F, B


def exact_constants(F, B, w_phi, s):
    """Theorem 1's constants for this plant and cost, computed here from first principles."""
    n = F.shape[0]
    P = solve_continuous_lyapunov(F.T, -np.eye(n))
    P = (P + P.T) / 2
    ev = np.linalg.eigvalsh(P)
    G = -np.linalg.solve(F, B)
    sv = np.linalg.svd(G, compute_uv=False)
    varying = s > 0
    g = np.linalg.norm(P @ np.linalg.inv(F), 2)
    return dict(d1=ev[0], d2=ev[-1], d3=(0.5 if varying else 1.0) / ev[-1], mu=w_phi + sv[-1] ** 2,
                l_u=w_phi, l_x=1.0, l_hu=sv[0], sigma_w=2 * g * g * s * s if varying else 0.0), G


def simulate_loop(seed: int, ref: str, perception: str, disturbance: bool, m: int, w_phi: float,
                  K: int = 50, tau_factor: float = 1.5, eta_frac: float = 0.6):
    """One closed loop; returns (|z_k| array, the BoundInputs, the report)."""
    rng = np.random.default_rng(seed)
    n = 2
    F, B = random_plant(rng, n, m)
    amp = rng.uniform(0.2, 1.0, n) * (1.0 if disturbance else 0.0)
    omega = rng.uniform(0.2, 1.5) if disturbance else 0.0
    ph = rng.uniform(0, 2 * np.pi)
    consts, G = exact_constants(F, B, w_phi, float(np.linalg.norm(amp)) * omega)
    # Pick tau and eta where the corrected M1 is Schur (percopt's closed forms; the test then
    # checks that they were right: the report must certify).
    probe = BoundInputs.from_mapping({**consts, "drift": 0.0, "eps": 0.0, "z0": 1.0}, tau=1.0, eta=0.1)
    from percopt_cli.control.bounds import eta_max_schur, tau_min_schur

    tau = tau_factor * tau_min_schur("corrected", probe)
    probe = BoundInputs.from_mapping({**consts, "drift": 0.0, "eps": 0.0, "z0": 1.0}, tau=tau, eta=0.1)
    eta = eta_frac * eta_max_schur("corrected", probe)

    # Reference x_d,k (n,) for k = 0..K.
    k = np.arange(K + 1)
    base = rng.uniform(-1, 1, n)
    if ref == "ramp":
        xd = base + np.outer(k, rng.uniform(-0.05, 0.05, n))
    elif ref == "jump":
        xd = np.where((k >= K // 3)[:, None], base + rng.uniform(-1, 1, n), base)
    else:
        xd = base + np.outer(np.sin(0.3 * k), rng.uniform(0.3, 1.0, n))
    t = k * tau
    wk = amp * np.sin(omega * t[:, None] + ph)            # w(t_k), (K+1, n)
    cw = -np.linalg.solve(F, wk.T).T                       # steady-state offset -F^-1 w

    # u*_k: min w_phi/2 |u|^2 + 1/2 |G u + c(w_k) - x_d,k|^2 over the box; the box is small
    # enough that it is active for part of the run.
    u_unc = np.array([np.linalg.lstsq(np.vstack([G, math.sqrt(w_phi) * np.eye(m)]),
                                      np.concatenate([xd[j] - cw[j], np.zeros(m)]), rcond=None)[0]
                      for j in range(K + 1)])
    half = 0.7 * np.max(np.abs(u_unc), axis=0) + 1e-3
    lo, hi = -half, half
    Aq = np.vstack([G, math.sqrt(w_phi) * np.eye(m)])
    u_star = np.array([lsq_linear(Aq, np.concatenate([xd[j] - cw[j], np.zeros(m)]), bounds=(lo, hi),
                                  tol=1e-13, method="bvls").x for j in range(K + 1)])
    x_star = u_star @ G.T + cw

    # Exact zero-order-hold step of [x, u, sin, cos].
    N = n + m + 2
    Aug = np.zeros((N, N))
    Aug[:n, :n] = F
    Aug[:n, n:n + m] = B
    Aug[:n, n + m] = amp                                    # w = amp * sin(omega t + ph)
    Aug[n + m, n + m + 1] = omega
    Aug[n + m + 1, n + m] = -omega
    Phi = expm(Aug * tau)

    eps = rng.uniform(0.01, 0.2)
    if perception == "bias":
        d = rng.standard_normal(n)
        err = np.tile(eps * d / np.linalg.norm(d), (K + 1, 1))
    else:
        dirs = rng.standard_normal((K + 1, n))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        err = dirs * (eps * np.sqrt(rng.random(K + 1)))[:, None]

    def step(u_prev, x_hat, j):
        grad = w_phi * u_prev + G.T @ (x_hat - xd[j])
        return np.clip(u_prev - eta * grad, lo, hi)

    x = rng.uniform(-2, 2, n)
    u = step(rng.uniform(lo, hi), x + err[0], 0)
    xs, us = [x], [u]
    y = np.concatenate([x, u, [math.sin(ph), math.cos(ph)]])
    for j in range(1, K + 1):
        y = Phi @ y                                           # flow with u_{j-1} held
        x = y[:n]
        u = step(u, x + err[j], j)
        y[n:n + m] = u
        xs.append(x)
        us.append(u)
    xs, us = np.array(xs), np.array(us)
    z = np.sqrt(np.sum((xs - x_star) ** 2, axis=1) + np.sum((us - u_star) ** 2, axis=1))
    drift = float(np.max(np.linalg.norm(np.diff(u_star, axis=0), axis=1)))
    inp = BoundInputs.from_mapping({**consts, "drift": drift, "eps": eps, "z0": float(z[0])}, tau=tau, eta=eta)
    active = bool(np.any(np.isclose(np.abs(u_star), half[None, :], atol=1e-9)))
    return z, inp, compute_report(inp, "all", K), active


def _check(z, report):
    out = {}
    for name in ("printed", "corrected", "tight"):
        v = report.variants[name]
        if v.bound is None:
            out[name] = None
            continue
        out[name] = float(np.max(z / v.bound))
    return out


@settings(max_examples=25, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), ref=st.sampled_from(REFS), perception=st.sampled_from(PERCEPTION),
       disturbance=st.booleans(), m=st.sampled_from([1, 2]), w_phi=st.sampled_from([0.0, 0.5]))
def test_corrected_and_tight_bounds_hold_on_exact_lti_loops(seed, ref, perception, disturbance, m, w_phi):
    z, inp, report, _ = simulate_loop(seed, ref, perception, disturbance, m, w_phi)
    assert report.variants["corrected"].certified, report.variants["corrected"].reason
    ratios = _check(z, report)
    # Every sample of the trajectory is under both bounds (tolerance: rounding only).
    assert ratios["corrected"] <= 1 + 1e-9, ratios
    assert ratios["tight"] <= 1 + 1e-9, ratios
    # The tight form is never looser than the corrected one.
    assert np.all(report.variants["tight"].bound <= report.variants["corrected"].bound * (1 + 1e-12))


def test_printed_bound_failure_rate_is_reported(record_property, capsys):
    """A deterministic batch of loops; corrected/tight hold everywhere, the printed failure rate is recorded."""
    stats = {"loops": 0, "printed_applies": 0, "printed_fails": 0, "max_printed_ratio": 0.0,
             "corrected_ratio": [], "active_box": 0}
    rng = np.random.default_rng(12345)
    for i in range(24):
        ref = REFS[i % 3]
        perception = PERCEPTION[(i // 3) % 2]
        disturbance = bool((i // 6) % 2)
        m = 1 + (i // 12) % 2
        z, inp, report, active = simulate_loop(int(rng.integers(1 << 30)), ref, perception, disturbance, m,
                                               w_phi=0.0, K=40, tau_factor=float(rng.uniform(1.05, 3.0)),
                                               eta_frac=float(rng.uniform(0.2, 0.95)))
        r = _check(z, report)
        stats["loops"] += 1
        stats["active_box"] += int(active)
        assert r["corrected"] <= 1 + 1e-9 and r["tight"] <= 1 + 1e-9, (i, r)
        stats["corrected_ratio"].append(r["corrected"])
        if r["printed"] is not None:
            stats["printed_applies"] += 1
            stats["max_printed_ratio"] = max(stats["max_printed_ratio"], r["printed"])
            stats["printed_fails"] += int(r["printed"] > 1)
    assert stats["active_box"] >= stats["loops"] // 2  # the box constraint is exercised
    summary = (f"{stats['loops']} exact LTI loops: corrected and tight held at every sample "
               f"(simulated/corrected bound: median {np.median(stats['corrected_ratio']):.3g}, max "
               f"{max(stats['corrected_ratio']):.3g}); printed bound applied in {stats['printed_applies']} and "
               f"was exceeded in {stats['printed_fails']} (max ratio {stats['max_printed_ratio']:.3g})")
    record_property("printed_failures", stats["printed_fails"])
    record_property("printed_applies", stats["printed_applies"])
    with capsys.disabled():
        print("\n" + summary)
    assert stats["printed_applies"] > 0


def test_z0_is_the_first_sample_of_the_bound_sequence_scale():
    # The transient term at k = 0 is at least |z_0| (N1 N2 r >= |P Q| >= 1 on the x-part), so
    # the bound at k = 0 is never below the simulated error: a direct check of P and Q.
    z, inp, report, _ = simulate_loop(7, "jump", "bias", False, 2, 0.0)
    for name in ("corrected", "tight"):
        assert report.variants[name].bound[0] >= z[0]


@pytest.mark.parametrize("seed", [3, 11])
def test_exact_constants_match_percopt_derivation(seed):
    """percopt's --derive for an lti config gives the same constants as this file's derivation."""
    from percopt_cli.control.bounds import derive_constants
    from percopt_cli.control.loop import ControlLoop
    from percopt_cli.core.config import load_config

    rng = np.random.default_rng(seed)
    F, B = random_plant(rng, 2, 2)
    cfg = load_config(None, [
        "plant.kind=lti", f"plant.A={F.tolist()}", f"plant.B={B.tolist()}", "cost.barrier=false",
        "cost.phi.kind=quadratic", "cost.phi.weight=0.5", "perception.kind=noisy", "perception.noise=0.03",
        # a U_c that holds u_-1 (the loop is built, and checked, before its constants are derived)
        "controller.Uc.lower=[-1e3, -1e3]", "controller.Uc.upper=[1e3, 1e3]",
    ])
    vals, src, kappa, _ = derive_constants(ControlLoop.from_config(cfg), delta=cfg.bounds.delta,
                                           perception=cfg.perception,
                                           names=("d1", "d2", "d3", "mu", "l_u", "l_x", "l_hu", "sigma_w", "eps"))
    ref, _ = exact_constants(F, B, 0.5, 0.0)
    for name, v in ref.items():
        assert vals[name] == pytest.approx(v, rel=1e-10, abs=1e-12), name
    assert vals["eps"] == 0.03
    assert kappa is None
    assert all(s.startswith("derived") for s in src.values())

"""bounds.py against independent computations: brute-force powers, eigenvalues, bisection, ODEs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from percopt_cli.control import bounds as bd
from percopt_cli.core.config import load_config
from percopt_cli.core.errors import ConfigError, ModelError


def _derive(cfg, **kw):
    """derive_constants on the config's built loop (as ``percopt bounds --derive`` does)."""
    from percopt_cli.control.loop import ControlLoop

    vals, src, kappa, _ = bd.derive_constants(ControlLoop.from_config(cfg), delta=cfg.bounds.delta,
                                              perception=cfg.perception, given_eps=cfg.bounds.constants.eps, **kw)
    return vals, src, kappa


def _resolve(cfg, **kw):
    from percopt_cli.control.loop import ControlLoop

    return bd.resolve_inputs(ControlLoop.from_config(cfg), cfg.bounds, cfg.perception, **kw)

BASE = dict(d1=1.0, d2=1.0, d3=2.0, mu=1.0, l_u=0.0, l_x=1.0, l_hu=1.0, sigma_w=0.0, drift=0.05, eps=0.02, z0=1.0)
SETTINGS = settings(max_examples=60, derandomize=True, deadline=None)


def inputs(tau=3.0, eta=0.2, **kw):
    return bd.BoundInputs.from_mapping({**BASE, **kw}, tau=tau, eta=eta)


def brute_ratios(M, c, horizon):
    """|M^k| / c^k for k = 0..horizon by repeated multiplication and numpy's SVD norm."""
    A = np.asarray(M) / c
    P = np.eye(2)
    out = [1.0]
    for _ in range(horizon):
        P = P @ A
        out.append(np.linalg.norm(P, 2))
    return np.array(out)


nonneg = st.floats(0.0, 1.5, allow_nan=False)


@SETTINGS
@given(a=nonneg, b=nonneg, c=nonneg, d=nonneg, t=st.floats(0.05, 0.95))
def test_r_M1_bounds_every_power_and_is_minimal(a, b, c, d, t):
    M = np.array([[a, b], [c, d]])
    rho = bd.spectral_radius(M)
    if not rho < 0.97:
        M = M * (0.97 / rho) * 0.9 if rho > 0 else M
        rho = bd.spectral_radius(M)
    cc = rho + (1 - rho) * t
    r, K = bd.r_of_c(M, cc)
    assert K is not None and r >= 1.0
    ratios = brute_ratios(M, cc, max(3 * K, 400))
    assert np.all(ratios <= r * (1 + 1e-9) + 1e-12)       # |M^k| <= r c^k for every k examined
    assert np.max(ratios[:K]) >= r * (1 - 1e-9)            # no smaller r does: it is attained


@SETTINGS
@given(a=nonneg, b=nonneg, c=nonneg, d=nonneg)
def test_lyapunov_r_is_valid_and_looser(a, b, c, d):
    M = np.array([[a, b], [c, d]])
    rho = bd.spectral_radius(M)
    if not 0 < rho < 0.95:
        M = M * (0.9 / rho) if rho > 0 else np.array([[0.5, 0.1], [0.2, 0.3]])
        rho = bd.spectral_radius(M)
    cc = (rho + 1) / 2
    r, _ = bd.r_of_c(M, cc)
    assert bd.lyapunov_r(M, cc) >= r * (1 - 1e-9)


@SETTINGS
@given(a=st.floats(0, 2), b=st.floats(0, 2), c=st.floats(0, 2), d=st.floats(0, 2))
def test_schur_test_agrees_with_eigenvalues(a, b, c, d):
    M = np.array([[a, b], [c, d]])
    rho = np.max(np.abs(np.linalg.eigvals(M)))
    if abs(rho - 1) < 1e-9:
        return
    schur, margin = bd.schur_2x2(M)
    assert schur == (rho < 1)


def test_r_of_c_for_a_jordan_block_and_a_nilpotent_matrix():
    # [[c, 1], [0, c]]^k = c^k [[1, k/c], [0, 1]]: with c_M1 = c' > c the sup is attained at the
    # k maximising c^k k / c'^k; brute force over a long horizon gives the same value.
    M = np.array([[0.5, 1.0], [0.0, 0.5]])
    r, K = bd.r_of_c(M, 0.6)
    ratios = brute_ratios(M, 0.6, 600)
    assert r == pytest.approx(ratios.max(), rel=1e-9)
    N = np.array([[0.0, 3.0], [0.0, 0.0]])
    r, K = bd.r_of_c(N, 0.5)
    assert r == pytest.approx(6.0) and K == 2           # |N| / c = 6, N^2 = 0


def test_corrected_matrices_match_THEORY_transcription():
    inp = inputs(tau=1.3, eta=0.17, d1=0.7, d2=1.9, d3=1.1, mu=0.8, l_u=0.3, l_x=1.4, l_hu=0.9)
    e = math.exp(-1.1 * 1.3 / 2)
    cw = e * math.sqrt(1.9 / 0.7)
    lip = 0.3 + 0.81 * 1.4
    cP = math.sqrt(1 - 0.17 * (2 * 0.8 - 0.17 * lip ** 2))
    X = 0.17 * 1.4 * 0.81
    M1, M2, M3 = bd.theorem_matrices("corrected", inp)
    np.testing.assert_allclose(M1, [[cP, 0.17 * 1.4 * 0.9 * e / math.sqrt(0.7)],
                                    [math.sqrt(1.9) * 0.9 * (1 + cP), cw * (1 + X)]], rtol=1e-14)
    np.testing.assert_allclose(M2, [[cP, 0.17 * 1.4 * 0.9], [math.sqrt(1.9) * 0.9 * (1 + cP), math.sqrt(1.9) * X]],
                               rtol=1e-14)
    np.testing.assert_allclose(M3[:, 0], [0.17 * 1.4 * 0.9 * math.sqrt(1.3) / math.sqrt(0.7),
                                          math.sqrt(1.9 / 0.7) * (1 + X) * math.sqrt(1.3)], rtol=1e-14)
    P1, P2, P3 = bd.theorem_matrices("printed", inp)
    np.testing.assert_allclose(P1, [[cP, 0.17 * 1.4 * 0.9 * cw / math.sqrt(0.7)],
                                    [cw * 0.9 * math.sqrt(0.7) * (1 + cP), cw * (1 + cw * X)]], rtol=1e-14)
    np.testing.assert_allclose(P3[:, 0], [cw * X * (math.sqrt(1.3) + 1), 0.17 * 1.4 * 0.9 * math.sqrt(1.3) / math.sqrt(0.7)],
                               rtol=1e-14)


def _rho_batch(variant, cons, tau, etas):
    """rho(M1) for many eta, M1 written out here from THEORY.md (independent of theorem_matrices)."""
    d1, d2, d3, mu, lu, lx, lh = (cons[k] for k in ("d1", "d2", "d3", "mu", "l_u", "l_x", "l_hu"))
    lip = lu + lh ** 2 * lx
    e = np.exp(-d3 * tau / 2)
    cw = e * np.sqrt(d2 / d1)
    cP = np.sqrt(np.maximum(1 - etas * (2 * mu - etas * lip ** 2), 0))
    X = etas * lx * lh ** 2
    M = np.empty(etas.shape + (2, 2))
    M[..., 0, 0] = cP
    if variant == "printed":
        M[..., 0, 1] = etas * lx * lh * cw / np.sqrt(d1)
        M[..., 1, 0] = cw * lh * np.sqrt(d1) * (1 + cP)
        M[..., 1, 1] = cw * (1 + cw * X)
    else:
        M[..., 0, 1] = etas * lx * lh * e / np.sqrt(d1)
        M[..., 1, 0] = np.sqrt(d2) * lh * (1 + cP)
        M[..., 1, 1] = cw * (1 + X)
    return np.max(np.abs(np.linalg.eigvals(M)), axis=-1)


cons_strategy = st.fixed_dictionaries({
    "d1": st.floats(0.3, 1.0), "ratio": st.floats(1.0, 3.0), "d3": st.floats(0.2, 3.0), "mu": st.floats(0.2, 1.0),
    "extra": st.floats(0.0, 1.0), "l_x": st.floats(0.5, 2.0), "l_hu": st.floats(0.3, 1.5),
})


def _cons(c):
    lip_needed = c["mu"] * (1 + c["extra"])          # l >= mu
    l_u = max(lip_needed - c["l_hu"] ** 2 * c["l_x"], 0.0)
    return {**BASE, "d1": c["d1"], "d2": c["d1"] * c["ratio"], "d3": c["d3"], "mu": c["mu"], "l_u": l_u,
            "l_x": c["l_x"], "l_hu": c["l_hu"]}


@settings(max_examples=30, derandomize=True, deadline=None)
@given(c=cons_strategy, variant=st.sampled_from(["printed", "corrected"]))
def test_tau_min_matches_bisection_on_rho(c, variant):
    cons = _cons(c)
    inp = bd.BoundInputs.from_mapping(cons, tau=1.0, eta=0.1)
    tmin = bd.tau_min_schur(variant, inp)
    assert tmin is not None and tmin > 0
    lip = inp.l
    etas = np.geomspace(1e-7, 2 * cons["mu"] / lip ** 2 * (1 - 1e-9), 600)

    def some_eta_works(tau):
        return bool(np.min(_rho_batch(variant, cons, tau, etas)) < 1)

    lo, hi = tmin * 0.5, tmin * 2
    assert not some_eta_works(lo) and some_eta_works(hi)
    for _ in range(50):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if some_eta_works(mid) else (mid, hi)
    # The grid's smallest eta (1e-7) limits how close to tau_min it can see.
    assert hi == pytest.approx(tmin, rel=1e-3)
    assert hi >= tmin * (1 - 1e-9)


@settings(max_examples=30, derandomize=True, deadline=None)
@given(c=cons_strategy, variant=st.sampled_from(["printed", "corrected"]), f=st.floats(1.1, 4.0))
def test_eta_max_matches_bisection_on_rho(c, variant, f):
    cons = _cons(c)
    probe = bd.BoundInputs.from_mapping(cons, tau=1.0, eta=0.1)
    tau = f * bd.tau_min_schur(variant, probe)
    inp = bd.BoundInputs.from_mapping(cons, tau=tau, eta=0.1)
    emax = bd.eta_max_schur(variant, inp)
    assert emax is not None and emax > 0
    rho = lambda eta: float(_rho_batch(variant, cons, tau, np.array([eta]))[0])  # noqa: E731
    assert rho(emax * 0.5) < 1 and rho(emax * 0.01) < 1
    lo, hi = emax * 0.5, 2 * cons["mu"] / inp.l ** 2
    assert rho(hi) >= 1 - 1e-12
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if rho(mid) < 1 else (lo, mid)
    assert lo == pytest.approx(emax, rel=1e-7)


def test_the_paper_tau_condition_does_not_make_M1_schur():
    inp = inputs(tau=0.05)
    rep = bd.compute_report(inp, "all", 5)
    assert rep.conditions["tau_condition"]["holds"]
    assert not rep.variants["corrected"].schur and not rep.variants["printed"].schur
    assert rep.conditions["tau_min_schur"]["corrected"] == pytest.approx(math.log(3) / 1.0 * 1.0)  # (0 - 2 log 1/3)/2


def test_bound_sequences_follow_their_formulas():
    inp = inputs(tau=2.5, eta=0.3, sigma_w=0.01, d1=0.8, d2=1.3)
    rep = bd.compute_report(inp, "all", 30)
    k = np.arange(31)
    v = rep.variants["corrected"]
    P, Q = bd.output_matrices(inp)
    N1, N2 = np.linalg.norm(P, 2), np.linalg.norm(Q, 2)
    nu = math.hypot(inp.drift, inp.eps)
    expect = N1 * N2 * v.r_M1 * v.c_M1 ** k * inp.z0 + N1 * v.r_M1 / (1 - v.c_M1) * (
        np.linalg.norm(v.M2, 2) * nu + np.linalg.norm(v.M3) * math.sqrt(inp.sigma_w))
    np.testing.assert_allclose(v.bound, expect, rtol=1e-12)
    p = rep.variants["printed"]
    m1, m2 = min(1, math.sqrt(0.8)), max(1, math.sqrt(1.3))
    b = p.r_M1 * p.c_M1 / (m1 * (1 + p.c_M1))
    expect = p.r_M1 * m2 / m1 * p.c_M1 ** (k + 1) * inp.z0 + b * np.linalg.norm(p.M3) * inp.sigma_w + b * np.linalg.norm(
        p.M2, 2) * nu
    np.testing.assert_allclose(p.bound, expect, rtol=1e-12)
    t = rep.variants["tight"]
    inv = np.linalg.inv(np.eye(2) - t.M1)
    drive = t.M2 @ [inp.drift, inp.eps] + t.M3[:, 0] * math.sqrt(inp.sigma_w)
    expect = [np.linalg.norm(P @ np.linalg.matrix_power(t.M1, j) @ Q, 2) * inp.z0 + np.linalg.norm(P @ inv @ drive)
              for j in k]
    np.testing.assert_allclose(t.bound, expect, rtol=1e-10)
    assert np.all(t.bound <= v.bound)
    # Minimising the asymptotic coefficient over c: no grid point of (rho, 1) does better.
    for cc in np.linspace(v.rho + 1e-4, 1 - 1e-4, 50):
        r, K = bd.r_of_c(v.M1, cc)
        if K is not None:
            assert v.r_M1 / (1 - v.c_M1) <= r / (1 - cc) * (1 + 1e-6)


def test_c_P_at_or_above_one_is_a_verdict_not_an_error():
    rep = bd.compute_report(inputs(eta=2.5), "corrected", 5)
    v = rep.variants["corrected"]
    assert not rep.certified and not v.certified and v.bound is None
    assert "c_P" in v.reason and "does not contract" in v.reason
    assert not rep.conditions["eta_condition"]["holds"]
    assert rep.conditions["eta_condition"]["margin"] == pytest.approx(2.0 - 2.5)


def test_warnings_for_inconsistent_constants():
    rep = bd.compute_report(inputs(d1=2.0, d2=1.0, mu=3.0, eta=0.5), "all", 3)
    text = " ".join(rep.warnings)
    assert "d2" in text and "mu" in text and "c_P is undefined" in text
    assert all(v.M1 is None and not v.certified for v in rep.variants.values())


def test_bad_constants_are_config_errors_naming_each():
    with pytest.raises(ConfigError) as exc:
        bd.BoundInputs.from_mapping({**BASE, "d1": 0.0, "d3": -1.0, "mu": None}, tau=0.0, eta=1.0)
    text = "\n".join(exc.value.problems)
    assert "bounds.constants.d1: must be > 0" in text and "bounds.constants.d3: must be > 0" in text
    assert "bounds.constants.mu: missing" in text and "--derive" in text
    assert "simulation.tau: must be > 0" in text


def test_json_has_the_documented_fields():
    d = json.loads(bd.compute_report(inputs(), "all", 4).to_json())
    for key in ("c_w", "c_P", "l", "m1", "m2", "constants", "conditions", "printed", "corrected", "tight"):
        assert key in d
    for key in ("tau_condition", "eta_condition", "tau_min_schur", "eta_max_schur", "schur_margin"):
        assert key in d["conditions"]
    for key in ("M1", "M2", "M3", "rho", "schur", "r_M1", "c_M1", "K", "b", "transient", "asymptotic", "bound"):
        assert key in d["corrected"]
    assert len(d["corrected"]["bound"]) == 5
    assert d["constants"]["d1"] == {"value": 1.0, "source": "config"}


# --------------------------------------------------------------------------- unicycle


def _brute_J(T):
    def window(phi0):
        sol = solve_ivp(lambda t, y: [-(y[0] + math.sin(y[0])), math.cos(y[0]) ** 2], (0, T), [phi0, 0.0],
                        rtol=1e-11, atol=1e-13)
        return sol.y[1, -1]

    grid = np.linspace(1e-3, math.pi, 300)
    vals = np.array([window(p) for p in grid])
    i = int(np.argmin(vals))
    from scipy.optimize import minimize_scalar

    res = minimize_scalar(window, bounds=(grid[max(i - 1, 0)], grid[min(i + 1, 299)]), method="bounded",
                          options={"xatol": 1e-10})
    return min(vals.min(), res.fun)


@pytest.mark.parametrize("T", [0.3, 1.0, 4.0])
def test_unicycle_J_matches_brute_force_over_headings(T):
    assert bd.unicycle_J(T) == pytest.approx(_brute_J(T), rel=1e-6, abs=1e-10)


def test_unicycle_J_small_T_asymptotics():
    T = 0.02
    assert bd.unicycle_J(T) == pytest.approx((math.pi / 2 + 1) ** 2 * T ** 3 / 12, rel=1e-2)
    Ts = [0.05, 0.2, 1.0, 3.0, 10.0]
    Js = [bd.unicycle_J(t) for t in Ts]
    assert all(a < b for a, b in zip(Js, Js[1:])) and all(j <= t for j, t in zip(Js, Ts))


def test_unicycle_contraction_holds_for_the_real_stabilizer():
    """|u - r(tau)| <= exp(-J(kappa tau)) |u - r(0)| along the paper's stabilized unicycle (any heading)."""
    kappa, tau = 2.0, 0.4
    cw = math.exp(-bd.unicycle_J(kappa * tau))
    rng = np.random.default_rng(0)

    def f(t, x, u):
        da, db = u[0] - x[0], u[1] - x[1]
        xi = math.hypot(da, db)
        phi = math.remainder(math.atan2(db, da) - x[2], 2 * math.pi)
        v = kappa * xi * math.cos(phi)
        w = kappa * (math.cos(phi) + 1) * math.sin(phi) + kappa * phi
        return [v * math.cos(x[2]), v * math.sin(x[2]), w]

    worst = 0.0
    for _ in range(40):
        x0 = np.array([*rng.uniform(-1, 1, 2), rng.uniform(-math.pi, math.pi)])
        u = rng.uniform(-1, 1, 2)
        sol = solve_ivp(f, (0, tau), x0, args=(u,), rtol=1e-10, atol=1e-12)
        ratio = np.hypot(*(u - sol.y[:2, -1])) / np.hypot(*(u - x0[:2]))
        worst = max(worst, ratio)
    assert worst <= cw * (1 + 1e-6)
    assert worst >= cw * 0.9 or cw > 0.99  # sampled headings come near the worst case


def test_unicycle_derivation_from_config():
    cfg = load_config(None, ["simulation.tau=0.5", "plant.kappa=2.0", "cost.lambda0=0.01", "bounds.delta=0.1"])
    vals, src, kappa = _derive(cfg, names=("d1", "d2", "d3", "mu", "l_u", "l_x", "l_hu", "sigma_w", "eps"))
    J = bd.unicycle_J(1.0)
    assert vals["d1"] == vals["d2"] == 1.0 and kappa == 2.0
    assert math.exp(-vals["d3"] * 0.5 / 2) == pytest.approx(math.exp(-J), rel=1e-12)
    assert vals["l_x"] == pytest.approx(1 + 0.01 * len(cfg.scene.obstacles) / 0.1 ** 2)
    assert vals["mu"] == 1.0 and vals["l_hu"] == 1.0 and vals["eps"] == 0.0
    inp = _resolve(cfg, derive=True)
    # tau_min through J: at tau_min, exp(-J(kappa tau)) equals corrected c*.
    tmin = bd.tau_min_schur("corrected", inp)
    g = inp.mu / (2 * inp.l_x * inp.l_hu ** 2)
    assert math.exp(-bd.unicycle_J(kappa * tmin)) == pytest.approx(g / (1 + g), rel=1e-6)


def _model_dir(tmp_path, name, meta):
    d = tmp_path / name
    d.mkdir()
    (d / "model.json").write_text(json.dumps(meta))
    return d


def test_eps_from_model_json_kinds_and_levels(tmp_path):
    """sup: the calibration set's largest error; conformal: eps_hat at the level asked for, else a clear error."""
    from percopt_cli.io.modelmeta import eps_from_model

    levels = {"0.01": {"delta": 0.01, "eps_hat_m": 0.02, "n_calibration": 2000, "needed": 99},
              "0.001": {"delta": 0.001, "eps_hat_m": 0.05, "n_calibration": 2000, "needed": 999},
              "0.0001": {"delta": 0.0001, "eps_hat_m": None, "n_calibration": 2000, "needed": 9999}}
    meta = {"eps_hat": {"delta": 0.01, "eps_hat_m": 0.02, "value": 0.02, "n_calibration": 2000},
            "eps_hat_levels": levels, "metrics": {"calibration": {"n": 2000, "max_m": 0.31}},
            "calibration": {"n": 2000, "seed": 7}}
    d = _model_dir(tmp_path, "issue13", meta)
    sup = eps_from_model(d, "sup", None)
    assert (sup.kind, sup.value, sup.n_set) == ("sup", 0.31, 2000) and "2000 calibration images" in sup.source
    assert "seed 7" in sup.source and "finite set" in sup.guarantee(53)
    c = eps_from_model(d, "conformal", 0.001)
    assert (c.value, c.delta, c.level) == (0.05, 0.001, pytest.approx(0.999))
    assert "1 - K delta = 0.947" in c.guarantee(53)
    assert eps_from_model(d, "conformal", None).delta == 0.01  # the model's own train.delta
    with pytest.raises(ModelError, match="too few"):
        eps_from_model(d, "conformal", 1e-4)
    with pytest.raises(ModelError, match=r"no eps_hat at bounds.eps.delta = 1e-05 \(levels in the file: 0.01, 0.001"):
        eps_from_model(d, "conformal", 1e-5)
    # main's layout: one level, no eps_hat_levels
    old = _model_dir(tmp_path, "main", {"eps_hat": {"delta": 0.01, "eps_hat_m": 0.04, "n_calibration": 500},
                                         "metrics": {"calibration": {"n": 500, "max_m": 0.2}}})
    assert eps_from_model(old, "conformal", None).value == 0.04
    with pytest.raises(ModelError, match="levels in the file: 0.01"):
        eps_from_model(old, "conformal", 1e-3)
    bare = _model_dir(tmp_path, "bare", {"eps_hat": 0.031})
    with pytest.raises(ModelError, match="no conformal level"):
        eps_from_model(bare, "conformal", None)
    with pytest.raises(ModelError, match="metrics.calibration.max_m"):
        eps_from_model(bare, "sup", None)
    with pytest.raises(ModelError, match="not found"):
        eps_from_model(tmp_path, "sup", None)


def test_eps_without_a_model():
    cfg = load_config(None, ["perception.kind=network"])
    with pytest.raises(ConfigError, match="needs --model"):
        _derive(cfg, names=("eps",))
    with pytest.raises(ConfigError, match="gaussian"):
        _derive(load_config(None, ["perception.kind=noisy", "perception.noise_kind=gaussian"]), names=("eps",))
    vals, src, _ = _derive(load_config(None, ["perception.kind=noisy", "perception.noise=0.02"]), names=("eps",))
    assert vals["eps"] == 0.02 and "perception.noise" in src["eps"]


def test_lti_sinusoidal_disturbance_derivation():
    A = [[-1.0, 0.0], [0.0, -2.0]]
    cfg = load_config(None, ["plant.kind=lti", f"plant.A={A}", "plant.B=[[1, 0], [0, 1]]", "plant.E=[[1, 0], [0, 1]]",
                             "plant.disturbance.kind=sinusoidal", "plant.disturbance.amplitude=[0.3, 0.4]",
                             "plant.disturbance.frequency=0.5", "cost.barrier=false"])
    vals, src, _ = _derive(cfg, names=("d1", "d2", "d3", "sigma_w"))
    P = np.diag([0.5, 0.25])                                  # A^T P + P A = -I
    s = 2 * math.pi * 0.5 * 0.5                               # sup|w'| <= 2 pi f |amplitude|
    g = np.linalg.norm(P @ np.linalg.inv(np.array(A)), 2)
    assert vals["d1"] == pytest.approx(0.25) and vals["d2"] == pytest.approx(0.5)
    assert vals["d3"] == pytest.approx(0.5 / 0.5)
    assert vals["sigma_w"] == pytest.approx(2 * g * g * s * s)


# --------------------------------------------------------------------------- logs


def test_compare_with_log_lists_every_violation():
    bound = np.array([2.0, 1.0, 0.5, 0.5])
    z = np.array([[1.0, 1.5, 0.2, np.nan], [0.5, 0.5, 0.6, 0.1]])
    cmp = bd.compare_with_log("corrected", bound, z)
    assert cmp.max_ratio == pytest.approx(1.5) and cmp.argmax == (0, 1)
    assert [(e, k) for e, k, _, _ in cmp.violations] == [(0, 1), (1, 2)]
    assert cmp.samples == 7


def test_drift_from_u_star():
    u = np.zeros((2, 4, 2))
    u[0, 2:] = [0.3, 0.4]
    u[1, 3] = [np.nan, np.nan]
    assert bd.drift_from_u_star(u) == pytest.approx(0.5)


# --------------------------------------------------------------------------- drive sequences


def test_scheduled_bound_with_a_constant_drift_is_below_tight_and_reaches_it():
    """sum_{j<k} M1^j <= (I - M1)^-1 elementwise: the recursion with the sup drive sits below tight, equal at the limit."""
    inp = inputs(drift=0.3, eps=0.02, z0=0.5)
    rep = bd.compute_report(inp, "tight", k=400)
    seq = bd.scheduled_bound(inp, "tight", np.full(401, inp.drift))
    assert np.all(seq <= rep.variants["tight"].bound * (1 + 1e-12))
    assert seq[-1] == pytest.approx(rep.variants["tight"].bound[-1], rel=1e-9)
    # A single jump at k = 5 and nothing else: the forced part is the impulse response M1^(k-5) M2 (d, 0) + eps terms.
    drift = np.zeros(401)
    drift[5] = 0.3
    seq = bd.scheduled_bound(inp, "tight", drift)
    M1, M2, _ = bd.theorem_matrices("tight", inp)
    P, Q = bd.output_matrices(inp)
    f = np.zeros(2)
    for k in range(1, 12):
        f = M1 @ f + M2 @ np.array([drift[k], inp.eps])
        trans = np.linalg.norm(P @ np.linalg.matrix_power(M1, k) @ Q, 2) * inp.z0
        assert seq[k] == pytest.approx(trans + np.linalg.norm(P @ f), rel=1e-12)


def test_a_posteriori_recursion_matches_an_explicit_iteration_with_a_held_step():
    inp = inputs(drift=0.0, eps=0.0, z0=0.0)
    E, K1 = 2, 8
    rng = np.random.default_rng(0)
    l_x = 1 + rng.random((E, K1))
    l_e = l_x + rng.random((E, K1))
    jump = rng.random((E, K1)) * 0.01
    drift, e = rng.random((E, K1)) * 0.1, rng.random((E, K1)) * 0.05
    held = np.zeros((E, K1), dtype=bool)
    held[1, 3] = True
    x0, u0 = np.array([0.2, 0.1]), np.array([0.05, 0.3])
    got = bd.a_posteriori_bound(inp, "tight", l_x=l_x, l_e=l_e, jump=jump, drift=drift, e=e, x_err0=x0, u_err0=u0,
                                held=held)
    P, Q = bd.output_matrices(inp)
    for ep in range(E):
        om = Q @ np.array([x0[ep], u0[ep]])
        assert got[ep, 0] == pytest.approx(np.linalg.norm(P @ om))
        for k in range(1, K1):
            if held[ep, k]:  # u_k = u_{k-1}: |du| grows by the drift, W decays without a jump
                om = np.array([om[0] + drift[ep, k], inp.e * om[1]])
            else:
                M1, M2, M3, M4 = bd.corrected_matrices(inp, l_x[ep, k], l_e[ep, k])
                om = M1 @ om + M2 @ np.array([drift[ep, k], e[ep, k]]) + M4 * jump[ep, k]
            assert got[ep, k] == pytest.approx(np.linalg.norm(P @ om), rel=1e-12)

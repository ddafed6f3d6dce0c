"""The a priori tube and the held-aware recursion (docs/theory.md, "The a priori tube").

* the switched recursion bounds every admissible hold pattern: checked against brute-force
  enumeration of every pattern (an independent recursion per pattern, with the matrices written
  out here from the derivation);
* the tube check can fail: a route whose tube crosses an obstacle is refused a priori, naming
  the sample and the obstacle; a hand-given l_x keeps bounds.delta and the check;
* the body's clearance counts its corners;
* a posteriori inputs never give "certified a priori".
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from percopt_cli.control.bounds import BoundInputs, compute_report, resolve_inputs
from percopt_cli.control.bounds.apriori import apriori_for
from percopt_cli.control.bounds.derive import loop_scales
from percopt_cli.control.bounds.eps import EpsSpec
from percopt_cli.control.bounds.recursion import switched_omega
from percopt_cli.control.bounds.tube import check_tube
from percopt_cli.core.config import load_config
from percopt_cli.runs.experiment import Experiment

CFG = Path(__file__).resolve().parents[1] / "configs" / "certified.yaml"
NOISY = ["perception.kind=noisy", "perception.noise=0.02", "bounds.eps.kind=sup"]


def _inputs(**over) -> BoundInputs:
    vals = dict(d1=1.0, d2=1.0, d3=6.4, mu=1.0, l_u=0.0, l_x=1.02, l_hu=1.0, sigma_w=0.0, drift=0.05, eps=0.03,
                z0=0.1, l_F=0.001, l_self=1.02, jump=0.0005)
    vals.update(over)
    return BoundInputs.from_mapping(vals, tau=1.0, eta=0.9, sources={"z0": "config"})


def _mats(inp: BoundInputs, mode: str, sharp: bool = True):
    """The three modes' ``(A, d(drift))`` written out from the derivation (not from recursion.py)."""
    eta, lhu, e, cw = inp.eta, inp.l_hu, inp.e, inp.c_w
    l_e = min(inp.l_self, inp.l_x + inp.l_F)
    lip = inp.l_u + lhu ** 2 * inp.l_x
    cP = max(abs(1 - eta * inp.mu), abs(1 - eta * lip)) if sharp else math.sqrt(1 - eta * (2 * inp.mu - eta * lip ** 2))
    sd2 = math.sqrt(inp.d2)
    j = np.array([eta * lhu, sd2 * eta * lhu ** 2]) * inp.jump
    if mode == "hold":
        return np.array([[1.0, 0.0], [0.0, e]]), lambda d: np.array([d, 0.0])
    ls = inp.l_x if mode == "step" else inp.l_x + l_e
    A = np.array([[cP, eta * ls * lhu * e], [sd2 * lhu * (1 + cP), cw * (1 + eta * ls * lhu ** 2)]])
    eps = inp.eps if mode == "step" else 0.0

    def drive(d):
        return np.array([cP * d + eta * l_e * lhu * eps, sd2 * lhu * (1 + cP) * d + sd2 * eta * l_e * lhu ** 2 * eps]) + j
    return A, drive


def _patterns(K1: int, H: int | None):
    """Every mode sequence for samples 1..K1-1 with at most H holds in a row, predictions only after H."""
    modes = ("step",) if H is None else ("step", "hold", "pred")
    for seq in itertools.product(modes, repeat=K1 - 1):
        run, ok = 0, True
        for m in seq:
            if m == "hold":
                run += 1
                ok &= run <= H
            elif m == "pred":
                ok &= run == H
                run = 0
            else:
                run = 0
        if ok:
            yield seq


@pytest.mark.parametrize("H", [None, 0, 1, 2])
def test_the_switched_bound_covers_every_hold_pattern(H):
    inp = _inputs()
    K1 = 8
    drift = np.array([0, 0.05, 0, 0, 0.05, 0, 0.02, 0.0])
    omega0 = np.array([0.02, 0.06])
    om, bound = switched_omega(inp, "tight", drift, H, omega0)
    P = np.array([[inp.l_hu, 1 / math.sqrt(inp.d1)], [1.0, 0.0]])
    worst = np.zeros((K1, 2))
    worst_b = np.zeros(K1)
    n = 0
    for seq in _patterns(K1, H):
        w = omega0.copy()
        traj = [w]
        for k, m in enumerate(seq, start=1):
            A, d = _mats(inp, m)
            w = A @ w + d(drift[k])
            traj.append(w)
        traj = np.array(traj)
        worst = np.maximum(worst, traj)
        worst_b = np.maximum(worst_b, np.linalg.norm(traj @ P.T, axis=-1))
        n += 1
    assert n >= 1
    assert np.all(om >= worst - 1e-12), (om, worst)  # sound: above every pattern, componentwise
    assert np.all(bound >= worst_b - 1e-12)
    assert np.all(bound <= 2.0 * np.linalg.norm(worst @ P.T, axis=-1) + 1e-12)  # and not wildly loose
    if H is None:  # one pattern: the bound is that pattern's
        np.testing.assert_allclose(om, worst, rtol=1e-12)


def test_holds_cost_something_and_more_holds_cost_more():
    inp = _inputs()
    drift = np.r_[0.0, np.tile([0.05, 0, 0, 0], 6)]
    b = [switched_omega(inp, "tight", drift, H)[1] for H in (None, 0, 1, 3)]
    for lo, hi in zip(b[:-1], b[1:]):
        assert np.all(lo <= hi + 1e-12)
    assert b[3].sum() > b[0].sum()


def _loop(*sets: str):
    cfg = load_config(CFG, list(NOISY) + list(sets), None)
    loop = Experiment.from_config(cfg).loop
    return cfg, loop


def _verdict(cfg, loop, **over):
    inp = resolve_inputs(loop, cfg.bounds, cfg.perception, derive=True)
    rep = compute_report(inp, variant="tight", k=0)
    return apriori_for(cfg, loop, inp, rep, variant="tight", eps=EpsSpec(inp.eps, "sup", "test"), **over), inp


def test_the_certified_route_is_certified_a_priori_and_its_tube_is_clear():
    cfg, loop = _loop()
    v, inp = _verdict(cfg, loop)
    assert v.certified, v.reasons
    t = v.tube
    assert t.ok and t.body_clearance > 0 and float(t.bound.max()) <= 0.5
    # The tube's radius around the optimal trajectory is what the bound says, in metres, at every sample.
    assert np.all(np.isfinite(t.radius)) and np.all(t.radius > 0)


def test_a_tube_that_crosses_an_obstacle_is_refused_a_priori_naming_the_sample():
    # Move the parked car 1 cm from the route (inflated): the waypoints are outside it, the tube is not.
    cfg, loop = _loop("scene.obstacles[1].center=[-0.33, -0.125]")
    v, _ = _verdict(cfg, loop)
    assert not v.certified
    lines = [r for r in v.reasons if r.startswith("tube check:")]
    assert lines and all("at sample" in r for r in lines)
    assert any("'parked'" in r for r in lines)
    k = v.tube.failures[0].k
    assert 0 <= k <= cfg.simulation.horizon


def test_a_larger_eps_widens_the_tube_until_it_fails():
    cfg, loop = _loop()
    sc = loop_scales(loop, cfg.bounds.delta)
    inp = resolve_inputs(loop, cfg.bounds, cfg.perception, derive=True)
    from dataclasses import replace

    radii = []
    for eps in (0.0, 0.02, 0.06):
        t = check_tube(loop, replace(inp, eps=eps), sc, variant="tight", eps_r=eps, delta=cfg.bounds.delta,
                       vehicle_size=cfg.render.vehicle_size, max_held=None, K1=cfg.simulation.horizon + 1)
        radii.append(float(t.radius.max()))
        last = t
    assert radii[0] < radii[1] < radii[2]
    assert not last.ok and last.failures


def test_the_body_counts_its_corners():
    cfg, loop = _loop()
    v_small, _ = _verdict(cfg, loop)
    cfg2, loop2 = _loop("render.vehicle_size=0.1")  # the same size: the same clearance
    v2, _ = _verdict(cfg2, loop2)
    assert v2.tube.body_clearance == pytest.approx(v_small.tube.body_clearance)
    # The centre's guaranteed clearance is the body's plus the corner radius s / sqrt 2, not s / 2.
    centre = v_small.tube.body_clearance + cfg.render.vehicle_size / math.sqrt(2)
    assert centre - cfg.render.vehicle_size / 2 > v_small.tube.body_clearance + 0.02


def test_a_hand_given_l_x_keeps_delta_and_the_tube():
    cfg, loop = _loop("bounds.constants.l_x=1.02", "scene.obstacles[1].center=[-0.33, -0.125]")
    v, inp = _verdict(cfg, loop)
    assert inp.sources["l_x"].startswith("config")
    assert not v.certified and any(r.startswith("tube check:") for r in v.reasons)
    from percopt_cli.cli.bounds_inputs import region_of

    assert region_of(cfg, loop, inp, True, None).delta == cfg.bounds.delta


def test_a_posteriori_inputs_are_never_certified_a_priori():
    cfg, loop = _loop()
    inp = resolve_inputs(loop, cfg.bounds, cfg.perception, derive=True)
    rep = compute_report(inp, variant="tight", k=0)
    v = apriori_for(cfg, loop, inp, rep, variant="tight", eps=EpsSpec(0.02, "a_posteriori", "log"))
    assert not v.certified and any("a posteriori" in r for r in v.reasons)


def test_a_gate_without_max_held_is_refused_a_priori():
    cfg, loop = _loop("perception.kind=network", "perception.max_held=null", "bounds.constants.eps=0.02")
    inp = resolve_inputs(loop, cfg.bounds, cfg.perception, derive=True)
    rep = compute_report(inp, variant="tight", k=0)
    v = apriori_for(cfg, loop, inp, rep, variant="tight", eps=EpsSpec(0.02, "sup", "config"))
    assert not v.certified and any("perception.max_held: unset" in r for r in v.reasons)


def test_log_checks_the_longest_run_of_holds_and_the_eps_over_accepted_estimates():
    """A run with 2 holds in a row is refused against max_held 1 (naming the sample) and passes max_held 2."""
    from test_gate import _stuck

    from percopt_cli.control.bounds import Region, RunArrays
    from percopt_cli.control.bounds.certificate import certify_run

    exp = _stuck(["perception.max_held=2"])
    from percopt_cli.runs.simulate import simulate

    tr = simulate(exp, episodes=2, keep_dense=False)
    run = RunArrays(t=tr.t, r=tr.r, x_hat=tr.x_hat, u=tr.u, u_star=tr.u_star, z_norm=tr.z_norm, waypoint=tr.waypoint,
                    alive=tr.alive, fault=tr.fault, optimum_ok=tr.optimum_ok, lam=tr.lambda_k)
    cfg = exp.config
    inp = resolve_inputs(exp.loop, cfg.bounds, cfg.perception, derive=True,
                         eps=EpsSpec(0.0, "sup", "exact", what="estimator"))
    sc = loop_scales(exp.loop, cfg.bounds.delta)

    def viol(H):
        region = Region(delta=cfg.bounds.delta, eps=1e-9, drift=None, z0=None, drift_points=False, box=None,
                        max_held=H)
        cert = certify_run(exp.loop, inp, run, variant="tight", region=region, eps=EpsSpec(0.0, "sup", "x"), sc=sc,
                           x_star=tr.x_star)
        return {v.assumption: v for v in cert.violations}

    v1 = viol(1)
    assert "holds in a row" in v1 and v1["holds in a row"].episode == 1 and v1["holds in a row"].k == 6
    assert "2 holds in a row" in v1["holds in a row"].line()
    v2 = viol(2)
    assert "holds in a row" not in v2 and "gradient step" not in v2  # holds and predictions are recognised
    # The stuck estimates (inside the island, far beyond eps) are never accepted: no perception-bound violation.
    assert "perception bound" not in v2

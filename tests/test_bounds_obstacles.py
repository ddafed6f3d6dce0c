"""The perception term with obstacles: F_k is built at the estimate (docs/theory.md, "F_k is built at the estimate").

An exact sampled-data loop (an LTI plant, ``x' = A x + B u``, position ``r = x``, integrated by
scipy's DOP853 at 1e-11) with a disc, a convex polygon and an enclosure, the barrier active,
and an adversarial estimator: at every sample ``x_hat_k = r_k + eps d`` with ``d`` the one of
32 directions that maximises the controller's gradient error ``|G(x_hat) - G(r)|``,
``G(p) = grad psi(p; F(p))``. The route passes the enclosure's corner diagonal (its medial
axis: the nearest wall, and F_k, jump there). The new corrected and tight bounds (error
coefficient ``l_x + l_F`` / ``l_self``, plus the enclosure's ``jump``) must hold at every
sample; the test reports whether the old coefficient (``l_x`` alone, no jump) fails, both
for the per-sample inequality it stands for and for the whole bound.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from percopt_cli.control.bounds import EpsSpec, Region, RunArrays, resolve_inputs
from percopt_cli.control.bounds.certificate import certify_run
from percopt_cli.control.bounds.derive import loop_scales
from percopt_cli.core.config import load_config
from percopt_cli.runs.experiment import Experiment
from percopt_cli.runs.simulate import simulate

EPS = 0.05
LAM = 0.003


def _config():
    obstacles = [
        {"name": "disc", "kind": "disc", "center": [-0.45, 0.55], "radius": 0.15},
        {"name": "block", "kind": "polygon", "vertices": [[0.55, -0.75], [0.85, -0.75], [0.85, -0.45]]},
        {"name": "walls", "kind": "enclosure", "vertices": [[-1, -1], [1, -1], [1, 1], [-1, 1]]},
    ]
    sets = [
        "plant.kind=lti", "plant.A=[[-1.2, 0.3], [-0.2, -1.5]]", "plant.B=[[1.2, 0.0], [0.1, 1.5]]",
        f"scene.obstacles={obstacles}",
        "scene.start=[-0.3, -0.4, 0.0]", "scene.waypoints=[[0.1, -0.4], [0.42, 0.42], [-0.1, 0.1]]", f"cost.lambda0={LAM}", "cost.gamma=0.0", "cost.safety=0.0",
        "controller.u0=[-0.3, -0.4]", "simulation.integrator=scipy", "simulation.substeps=4",
        "simulation.horizon=36", "simulation.start_spread=[0.0, 0.0]", "bounds.delta=0.08",
        f"bounds.constants.eps={EPS}", "perception.kind=noisy", f"perception.noise={EPS}",
    ]
    return load_config(None, sets)


class Adversary:
    """``x_hat = r + eps d``, ``d`` maximising ``|G(x_hat) - G(r)|`` over 32 directions (G's barrier at ``LAM``)."""

    needs_images = False

    def __init__(self, loop):
        self.loop = loop
        ang = np.linspace(0, 2 * np.pi, 32, endpoint=False)
        self.dirs = np.stack([np.cos(ang), np.sin(ang)], axis=-1)

    def barrier(self, p: np.ndarray) -> np.ndarray:
        _, a, b = self.loop.free_space(p, 0.0)
        s = b - np.einsum("nmj,nj->nm", a, p)
        return LAM * np.einsum("nmj,nm->nj", a, 1.0 / np.where(s > 0, s, np.nan))

    def estimate(self, pose: np.ndarray) -> np.ndarray:
        r = np.asarray(pose, dtype=np.float64)[:, :2]
        E, D = r.shape[0], self.dirs.shape[0]
        cand = (r[:, None] + EPS * self.dirs[None]).reshape(-1, 2)
        err = (cand - np.repeat(r, D, axis=0)) + self.barrier(cand) - np.repeat(self.barrier(r), D, axis=0)
        score = np.nan_to_num(np.linalg.norm(err, axis=1), nan=-1.0).reshape(E, D)
        return r + EPS * self.dirs[np.argmax(score, axis=1)]


def _run():
    cfg = _config()
    exp = Experiment.from_config(cfg)
    inp = resolve_inputs(exp.loop, cfg.bounds, cfg.perception, derive=True)
    # tau and eta where the corrected M1 is Schur, from percopt's closed forms.
    from percopt_cli.control.bounds import eta_max_schur, tau_min_schur

    tau = 1.6 * tau_min_schur("corrected", inp)
    probe = dataclasses.replace(inp, tau=tau)
    eta = 0.6 * eta_max_schur("corrected", probe)
    sched = cfg.controller.schedule.model_copy(update={"period": 12 * tau})
    cfg = cfg.model_copy(update={
        "simulation": cfg.simulation.model_copy(update={"tau": tau}),
        "controller": cfg.controller.model_copy(update={"eta": eta, "schedule": sched})})
    adv = Adversary(Experiment.from_config(cfg).loop)
    exp = Experiment.from_config(cfg, estimator=adv)
    tr = simulate(exp, episodes=1, label="perception", keep_dense=True)
    inp = resolve_inputs(exp.loop, cfg.bounds, cfg.perception, derive=True)
    run = RunArrays(t=tr.t, r=tr.r, x_hat=tr.x_hat, u=tr.u, u_star=tr.u_star, z_norm=tr.z_norm, waypoint=tr.waypoint,
                    alive=tr.alive, fault=tr.fault, optimum_ok=tr.optimum_ok, lam=tr.lambda_k,
                    dense_t=tr.dense_t, dense_x=tr.dense_x)
    eps = EpsSpec(EPS, "sup", "test", what="estimator")
    region = Region(delta=cfg.bounds.delta, eps=EPS, drift=inp.drift, z0=inp.z0, drift_points=True,
                    box=(exp.loop.uc.lower, exp.loop.uc.upper))
    return exp, inp, run, tr, region, eps


@pytest.fixture(scope="module")
def adversarial():
    exp, inp, run, tr, region, eps = _run()
    cert = certify_run(exp.loop, inp, run, variant="all", region=region, eps=eps,
                       sc=loop_scales(exp.loop, 0.08), x_star=tr.x_star)
    return exp, inp, run, tr, region, eps, cert


def test_the_new_bound_holds_under_adversarial_perception(adversarial, record_property):
    exp, inp, run, tr, region, eps, cert = adversarial
    assert not cert.violations, [v.line() for v in cert.violations]  # the run is inside the derivation's region
    assert inp.l_F > 0 and inp.jump > 0
    assert cert.certified_apriori
    for name in ("corrected", "tight", "scheduled", "a_posteriori"):
        c = cert.comparisons[name]
        assert c.samples == run.z_norm.size and not c.violations, name
        assert cert.dense[name]["above"] == 0, name
    # The per-sample inequality each coefficient stands for, at the constants of the region each
    # sample visited (what "certified for this run" and the a posteriori recursion use).
    from percopt_cli.control.bounds import a_posteriori_bound, compute_report, run_constants, run_geometry

    rc = run_constants(run, run_geometry(exp.loop, run), exp.loop.margin, True)
    adv = exp.estimator
    gap = np.linalg.norm((run.x_hat[0] + adv.barrier(run.x_hat[0])) - (run.r[0] + adv.barrier(run.r[0])), axis=1)
    e = run.e[0]
    l_e = np.minimum(rc.l_self, rc.l_x + rc.l_F)[0]
    assert np.all(gap <= (l_e * e + rc.jump[0]) * (1 + 1e-9) + 1e-12)
    old = gap > rc.l_x[0] * e * (1 + 1e-9)
    assert old.any()  # the adversary crossed the enclosure's medial axis, where F_k jumps
    # The whole bound with the old coefficient (l_x alone, no jump): a priori and a posteriori.
    rep = compute_report(dataclasses.replace(inp, l_F=0.0, l_self=None, jump=0.0), variant="all",
                         k=run.z_norm.shape[1] - 1)
    ratios = {n: float(np.max(run.z_norm[0] / rep.variants[n].bound)) for n in ("corrected", "tight")}
    drift = np.zeros_like(run.z_norm)
    drift[:, 1:] = np.linalg.norm(np.diff(run.u_star, axis=1), axis=-1)
    u0 = np.linalg.norm(run.u[:, 0] - run.u_star[:, 0], axis=-1)
    post_old = a_posteriori_bound(inp, "tight", l_x=rc.l_x, l_e=rc.l_x, jump=0 * rc.jump, drift=drift, e=run.e,
                                  x_err0=np.sqrt(np.maximum(run.z_norm[:, 0] ** 2 - u0 ** 2, 0)), u_err0=u0)
    ratios["a_posteriori"] = float(np.max(run.z_norm / post_old))
    verdict = " ".join(f"{n} {'held' if r <= 1 else 'FAILED'} (max |z|/bound {r:.3g})" for n, r in ratios.items())
    line = (f"adversarial eps = {EPS}: the old coefficient's inequality |G(x_hat) - G(r)| <= l_x |e| fails at "
            f"{int(old.sum())} of {old.size} samples (the enclosure's nearest wall changed between r and x_hat), "
            f"by up to {float(np.max(gap - rc.l_x[0] * e)):.3g}; the old bounds: {verdict}; the new ones held (max "
            f"|z|/bound corrected {cert.comparisons['corrected'].max_ratio:.3g}, tight "
            f"{cert.comparisons['tight'].max_ratio:.3g}, a posteriori {cert.comparisons['a_posteriori'].max_ratio:.3g})")
    record_property("old_coefficient", line)
    print("\n" + line)

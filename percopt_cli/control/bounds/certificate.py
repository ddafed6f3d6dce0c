"""A run against Theorem 1: the a priori verdict, the region check, the run's own constants (``bounds --log``).

:func:`certify_run` takes the loop the run was made with, the a priori constants, the run's
arrays and the region the derivation assumed, and gives a :class:`Certificate`:

* ``apriori``: the theorem at the a priori constants; "certified a priori" needs it certified
  *and* the region to contain the run (no :class:`~.region.Violation`);
* ``run_report``: the theorem at the constants of the region the run visited (local ``l_x``,
  ``l_F``, ``l_self``, ``jump``, the measured drift, ``|z_0|`` and largest perception error):
  "certified for this run";
* ``scheduled``: the a priori recursion (tight form) driven by a time schedule's known drift;
* ``posterior`` (``a_posteriori``): per episode, the recursion with each sample's constants and
  measured drive (a posteriori, a check of this run, not a guarantee for another);
* the comparison of every bound with the simulated ``|z_k|`` and, between samples, with the
  dense path ``|z(t)|``.

Pure numpy; it never prints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from percopt_cli.control.bounds.apriori import AprioriVerdict
from percopt_cli.control.bounds.derive import Scales, scheduled_drift
from percopt_cli.control.bounds.eps import EpsSpec
from percopt_cli.control.bounds.recursion import a_posteriori_bound, scheduled_bound
from percopt_cli.control.bounds.region import (
    Region,
    RunArrays,
    Violation,
    _check,
    run_constants,
    run_geometry,
    skipped_steps,
    step_modes,
    violations,
)
from percopt_cli.control.bounds.report import BoundReport, LogComparison, compare_with_log, compute_report
from percopt_cli.control.bounds.theorem import BoundInputs
from percopt_cli.control.loop import ControlLoop, into_free_space
from percopt_cli.core.reprs import short_repr

__all__ = ["Certificate", "certificate_json", "certify_run", "contradictions", "dense_errors", "tightness",
           "verdict_lines"]


@dataclass(frozen=True)
class Certificate:
    """Everything ``bounds --log`` concludes about one run (see the module docstring)."""

    __repr__ = short_repr

    apriori: BoundReport
    region: Region
    violations: tuple[Violation, ...]
    run_report: BoundReport
    run_info: dict[str, Any]
    scheduled: dict[str, np.ndarray]
    posterior: dict[str, np.ndarray]
    comparisons: dict[str, LogComparison]
    dense: dict[str, dict[str, Any]]
    eps: EpsSpec
    K: int
    deciding: str = "corrected"
    ratios: dict[str, Any] = field(default_factory=dict)
    verdict: AprioriVerdict | None = None  # the a priori verdict (tube, a priori inputs), None: not checked

    @property
    def certified_apriori(self) -> bool:
        """The a priori constants certify, the run stayed in their region, and the tube and inputs are a priori."""
        ok = self.verdict is None or self.verdict.certified
        return ok and self.apriori.variants[self.deciding].certified and not self.violations

    @property
    def certified_run(self) -> bool:
        return self.run_report.variants[self.deciding].certified and not self.hard_violations

    @property
    def hard_violations(self) -> tuple[Violation, ...]:
        """Violations no constant can absorb: a skipped step, no optimum, an episode that ended."""
        return tuple(v for v in self.violations if v.assumption in ("gradient step", "optimum", "the run"))

    def sequences(self) -> dict[str, np.ndarray]:
        """Every bound sequence ``(K1,)`` by name (a posteriori: the largest over episodes)."""
        out: dict[str, np.ndarray] = {}
        for name, v in self.apriori.variants.items():
            if v.bound is not None:
                out[name] = v.bound
        for name, b in self.scheduled.items():
            out[name] = b
        for name, v in self.run_report.variants.items():
            if v.bound is not None:
                out[f"run_{name}"] = v.bound
        for name, b in self.posterior.items():
            out[name] = np.max(np.where(np.isfinite(b), b, np.inf), axis=0)
        return out


def _with_predictions(loop: ControlLoop, run: RunArrays, predicted: np.ndarray, delta: float) -> RunArrays:
    """The run with ``x_hat_k`` replaced by the estimate the step used where it was predicted."""
    if not predicted.any():
        return run
    x_hat = run.x_hat.copy()
    for e, k in np.argwhere(predicted):
        H, c = loop.plant.output_map(float(run.t[k]))
        u_prev = loop.u0 if k == 0 else run.u[e, k - 1]
        x_hat[e, k] = into_free_space(loop, (u_prev @ H.T + c)[None], float(run.t[k]), delta)[0]
    return replace(run, x_hat=x_hat)


def _body_at_samples(loop: ControlLoop, run: RunArrays, geom, region: Region) -> list[Violation]:
    """The body's clearance (its corners) at every sample of every episode, from ``r_k``'s own slack."""
    if region.body is None or geom.self_r.shape[-1] == 0:
        return []
    body = np.min(geom.self_r, axis=-1) + loop.margin - region.body
    out: list[Violation] = []
    _check(out, "body clearance at the samples", "the vehicle's body (its corners) clear of every obstacle at every "
           "sample", body, run.live & (body < 0), largest=False, fmt="a corner {:.4g} m from an obstacle")
    return out


def _dense_region(loop: ControlLoop, run: RunArrays, region: Region) -> list[Violation]:
    """The dense path between samples: the body's clearance (its corners) from every obstacle."""
    if run.dense_x is None or run.dense_t is None or run.dense_x.shape[0] == 0 or loop.scene.n_obstacles == 0:
        return []
    L, J, _ = run.dense_x.shape
    pos = loop.plant.position(run.dense_x.reshape(-1, run.dense_x.shape[-1]))
    t = np.broadcast_to(run.dense_t[None], (L, J)).reshape(-1)
    clear = loop.scene.obstacle_clearance(pos, t).min(axis=-1).reshape(L, J)
    K1 = run.z_norm.shape[1]
    sub = max(1, (J - 1) // max(K1 - 1, 1))
    k_of = np.minimum(np.arange(J) // sub, K1 - 1)
    per_k = np.full((L, K1), np.inf)  # the smallest clearance on each interval [t_k, t_k+1]
    np.minimum.at(per_k, (slice(None), k_of), clear)
    out: list[Violation] = []
    if region.body is not None:
        body = per_k - region.body
        live = run.live[:L]
        _check(out, "body clearance", "the vehicle's body (its corners) clear of every obstacle between samples",
               body, live & (body < 0), largest=False, fmt="a corner {:.4g} m from an obstacle (dense path)")
    return out


def _run_inputs(inp: BoundInputs, run: RunArrays, sup: dict[str, float], sc: Scales) -> BoundInputs:
    """The a priori inputs with the region-dependent constants replaced by the run's."""
    c2 = sc.c_norm ** 2
    drift = np.linalg.norm(np.diff(run.u_star, axis=1), axis=-1)
    drift = float(np.max(drift[run.valid[:, 1:]], initial=0.0))
    e = float(np.max(run.e[run.valid], initial=0.0)) * sc.eps_scale
    z0 = float(np.max(run.z_norm[:, 0][np.isfinite(run.z_norm[:, 0])], initial=0.0))
    src = dict(inp.sources)
    src.update(l_x="run: max over samples of 1 + lambda_k sum_i 1 / s_i^2 (the slacks the run had)",
               l_F="run: max over samples of sum lambda_k / ((margin + rho0 + s) s)",
               l_self="run: max over samples of 1 + lambda_k sum_i 1 / s_i^2 along [r_k, x_hat_k]",
               jump="run: max lambda_k (1 / s(x_hat) + 1 / s(r)) where an enclosure's nearest wall changed",
               drift="log: sup |u*_k - u*_k-1|", eps="log: the largest perception error the run saw",
               z0="log: max over episodes of |z_0|")
    return replace(inp, l_x=sup["l_x"] * c2, l_F=sup["l_F"] * c2, l_self=sup["l_self"] * c2,
                   jump=sup["jump"] * sc.c_norm, drift=drift, eps=e, z0=z0, sources=src)


def _posterior(inp: BoundInputs, run: RunArrays, rc, sc: Scales, held: np.ndarray) -> dict[str, np.ndarray]:
    c2 = sc.c_norm ** 2
    drift = np.zeros_like(run.z_norm)
    drift[:, 1:] = np.linalg.norm(np.diff(run.u_star, axis=1), axis=-1)
    u_err0 = np.linalg.norm(run.u[:, 0] - run.u_star[:, 0], axis=-1)
    x_err0 = np.sqrt(np.maximum(run.z_norm[:, 0] ** 2 - u_err0 ** 2, 0.0))
    bad = ~run.live
    l_e = np.minimum(rc.l_self, rc.l_x + rc.l_F)
    b = a_posteriori_bound(inp, "tight", l_x=rc.l_x * c2, l_e=l_e * c2, jump=rc.jump * sc.c_norm, drift=drift,
                           e=run.e * sc.eps_scale, x_err0=x_err0, u_err0=u_err0, held=held)
    return {"a_posteriori": np.where(bad, np.nan, b)}


def dense_errors(loop: ControlLoop, run: RunArrays, x_star: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """``(|z(t)| (L, J), interval index k (J,))`` on the dense path, ``z(t) = (x(t) - x*_k, u_k - u*_k)``."""
    if run.dense_x is None or run.dense_t is None or run.dense_x.shape[0] == 0:
        return None
    L = run.dense_x.shape[0]
    K = run.z_norm.shape[1] - 1
    J = run.dense_x.shape[1]
    sub = max(1, (J - 1) // max(K, 1))
    k = np.minimum(np.arange(J) // sub, K)
    xs = x_star[:L][:, k]
    dx = loop.plant.state_error(run.dense_x.reshape(-1, run.dense_x.shape[-1]), xs.reshape(-1, xs.shape[-1]))
    du = np.linalg.norm(run.u[:L][:, k] - run.u_star[:L][:, k], axis=-1)
    return np.hypot(dx.reshape(L, J), du), k


def _dense_check(between: np.ndarray, dense: tuple[np.ndarray, np.ndarray] | None, live: np.ndarray) -> dict | None:
    if dense is None:
        return None
    z, k = dense
    b = between[k][None]
    ok = np.isfinite(z) & live[: z.shape[0]][:, k]
    above = ok & (z > b * (1 + 1e-9))
    return {"points": int(ok.sum()), "above": int(above.sum()),
            "max_ratio": float(np.max(np.where(ok, z / b, 0.0), initial=0.0))}


def tightness(bound: np.ndarray, z: np.ndarray, live: np.ndarray) -> dict[str, float | None]:
    """``max_k |z_k| / bound_k``, and the bound's value at the end against the largest ``|z_k|`` over the last half."""
    zz = np.where(live, z, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = float(np.nanmax(zz / bound[None, : z.shape[1]])) if np.isfinite(zz).any() else math.nan
    half = zz[:, z.shape[1] // 2:]
    zmax = float(np.nanmax(half)) if np.isfinite(half).any() else math.nan
    return {"max_ratio": ratio, "bound_end": float(bound[z.shape[1] - 1]), "z_max_last_half": zmax,
            "bound_over_z_last_half": float(bound[z.shape[1] - 1] / zmax) if zmax and zmax > 0 else None}


def certify_run(loop: ControlLoop, inp: BoundInputs, run: RunArrays, *, variant: str, region: Region,
                eps: EpsSpec, sc: Scales, x_star: np.ndarray, verdict: AprioriVerdict | None = None) -> Certificate:
    """Check ``run`` against the a priori constants ``inp`` and ``region``; see :class:`Certificate`."""
    K1 = run.z_norm.shape[1]
    k_seq = K1 - 1
    apriori = compute_report(inp, variant=variant, k=k_seq)
    d_pred = region.delta if region.delta is not None else 0.0
    held, predicted, other = step_modes(loop, run, d_pred)
    run = _with_predictions(loop, run, predicted, d_pred)
    geom = run_geometry(loop, run)
    if region.max_held is None:
        skipped = skipped_steps(loop, run)
        viol = violations(run, geom, region, skipped)
    else:
        skipped = held
        viol = violations(run, geom, region, other, held=held, predicted=predicted)
    viol = tuple(viol + _body_at_samples(loop, run, geom, region) + _dense_region(loop, run, region))
    rc = run_constants(run, geom, loop.margin, bool(loop.cost.psi.barrier))
    sup = rc.sup(run.valid)
    run_inp = _run_inputs(inp, run, sup, sc)
    run_report = compute_report(run_inp, variant=variant, k=k_seq)
    drift_seq = scheduled_drift(loop, sc, inp.mu, K1) if "drift" in inp.sources and \
        inp.sources["drift"].startswith("derived") else None
    scheduled = {}
    if drift_seq is not None and _certifies(apriori, "tight", inp):
        scheduled["scheduled"] = scheduled_bound(inp, "tight", drift_seq)
    if verdict is not None and verdict.tube is not None and verdict.tube.bound.shape[0] >= K1:
        scheduled["held_aware"] = verdict.tube.bound[:K1]  # the tube's bound: every hold pattern max_held allows
    posterior = _posterior(inp, run, rc, sc, skipped)
    deciding = "corrected" if variant == "all" else variant
    cert = Certificate(apriori=apriori, region=region, violations=viol, run_report=run_report,
                       run_info={"min_slack": rc.min_slack, "min_slack_at": list(rc.where), **sup, "mu": inp.mu,
                                 "drift": run_inp.drift, "z0": run_inp.z0, "eps": run_inp.eps},
                       scheduled=scheduled, posterior=posterior, comparisons={}, dense={}, eps=eps, K=K1,
                       deciding=deciding, verdict=verdict)
    dense = dense_errors(loop, run, x_star)
    live = run.live
    comps, dchecks, ratios = {}, {}, {}
    for name, seq in cert.sequences().items():
        comps[name] = compare_with_log(name, seq, np.where(live, run.z_norm, np.nan))
        beta = 0.0 if name.endswith("printed") else inp.beta
        dchecks[name] = _dense_check(seq + beta, dense, live)
        ratios[name] = tightness(seq, run.z_norm, live)
    for name, b in posterior.items():
        comps[name] = _per_episode(name, b, run.z_norm, live)
    return replace(cert, comparisons=comps, dense=dchecks, ratios=ratios)


def _certifies(report: BoundReport, name: str, inp: BoundInputs) -> bool:
    """Whether ``name`` certifies in ``report`` (computed from ``inp`` when the report has not that variant)."""
    v = report.variants.get(name)
    if v is None:
        v = compute_report(inp, variant=name, k=0).variants[name]
    return v.certified


def _per_episode(name: str, bound: np.ndarray, z: np.ndarray, live: np.ndarray) -> LogComparison:
    """Each episode's ``|z_k|`` against its own a posteriori bound."""
    ok = live & np.isfinite(z)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(ok, z / bound, -np.inf)
    flat = int(np.argmax(ratio))
    e, k = divmod(flat, z.shape[1])
    viol = np.argwhere(ok & (z > bound * (1 + 1e-9)))
    return LogComparison(variant=name, max_ratio=float(ratio[e, k]) if ok.any() else math.nan,
                         argmax=(int(e), int(k)), samples=int(ok.sum()),
                         violations=tuple((int(i), int(j), float(z[i, j]), float(bound[i, j])) for i, j in viol))


def certificate_json(cert: Certificate) -> dict[str, Any]:
    """The certificate's verdicts, region, violations, run constants and checks (JSON-ready)."""
    cmp = [c.to_dict() for c in cert.comparisons.values()]
    return {
        "verdicts": {"variant": cert.deciding, "certified_a_priori": cert.certified_apriori,
                     "certified_for_this_run": cert.certified_run,
                     "verdict": "certified a priori" if cert.certified_apriori else
                     "certified for this run" if cert.certified_run else "not certified"},
        "a_priori": None if cert.verdict is None else cert.verdict.to_dict(cert.apriori.inputs.tau),
        "region": cert.region.lines(), "violations": [v.to_dict() for v in cert.violations],
        "run_constants": {k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                          for k, v in cert.run_info.items()},
        "run": cert.run_report.to_dict(), "comparisons": cmp, "dense": cert.dense,
        "tightness": {n: {k: (None if v is None or not np.isfinite(v) else v) for k, v in d.items()}
                      for n, d in cert.ratios.items()},
        "scheduled": {n: [float(x) for x in b] for n, b in cert.scheduled.items()},
        "eps": cert.eps.to_dict(cert.K), "guarantee": cert.eps.guarantee(cert.K),
    }


def contradictions(cert: Certificate) -> list[str]:
    """Samples above a bound whose premises the run met: none should exist (one line each bound)."""
    premise = {"corrected": cert.certified_apriori, "tight": cert.certified_apriori,
               "scheduled": cert.certified_apriori, "held_aware": cert.certified_apriori, "run_corrected": cert.certified_run,
               "run_tight": cert.certified_run, "a_posteriori": not cert.hard_violations}
    out = []
    for name, c in cert.comparisons.items():
        if premise.get(name) and c.violations:
            e, k, z, b = c.violations[0]
            out.append(f"the run exceeds the {name} bound, whose assumptions it met, at episode {e}, sample {k}: "
                       f"|z| = {z:.4g} > {b:.4g} ({len(c.violations)} samples); please report this")
        dense = cert.dense.get(name)
        if premise.get(name) and dense and dense["above"]:
            out.append(f"the dense path exceeds the {name} bound between samples, whose assumptions the run met, at "
                       f"{dense['above']} points (max ratio {dense['max_ratio']:.4g}); please report this")
    return out


def verdict_lines(cert: Certificate) -> list[str]:
    """Why the run is not certified a priori, one line each (the exit-1 lines of ``bounds --log``)."""
    lines = [f"{cert.deciding}: {v.reason}" for n, v in cert.apriori.variants.items()
             if n == cert.deciding and not v.certified]
    apriori = [r for r in (cert.verdict.reasons if cert.verdict is not None else ()) if r not in lines]
    if cert.certified_run and not cert.certified_apriori:
        apriori.append("certified for this run only (not a priori)")
    return lines + apriori + [v.line() for v in cert.violations] + contradictions(cert)

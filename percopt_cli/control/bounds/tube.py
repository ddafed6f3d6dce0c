"""The a priori tube: where the loop can be if the bound holds, checked against the region the bound needs.

Theorem 1's constants are derived on a region (every slack the recursion uses ``>= delta``).
:func:`check_tube` turns the a priori bound into the set of positions the loop can reach and
checks that this set lies in the region, so that the region is a consequence of the bound (by
induction over ``k``) and not an assumption (docs/theory.md, "The a priori tube"):

* the nominal optimum ``u_bar_k`` of the time schedule's target (no barrier; the barrier moves
  ``u*_k`` by at most ``|H| lambda0 M / (delta mu)``, evaluated at ``u_bar_k``), its position
  ``p_k = H u_bar_k + c``;
* :func:`~.recursion.switched_omega` bounds ``omega_k = (|u_k - u*_k|, W_k)`` over every hold
  pattern ``perception.max_held`` allows; from it, balls around ``p_k`` and ``p_{k-1}`` that
  hold the true position ``r_k``, the estimate, ``h(u_k)``, ``h(u_{k-1})``, the optimum and the
  path between samples (a point lies in each of its balls, so the best one per obstacle counts);
* a ball ``B(c, rho)`` keeps the slack of every point ``y`` in ``F`` built at any ``q`` of a
  ball ``B(c', rho')`` at least ``s(c'; c') - 2 rho' - rho - |c - c'|`` (the slack is
  ``d(q) - margin - a(q)^T (y - q)``, ``d`` 1-Lipschitz), and its own slack ``s(c; c) - rho``;
* the vehicle's body (a square of side ``render.vehicle_size``, any heading) lies within
  ``vehicle_size / sqrt 2`` of its centre: the body's clearance is the centre's distance minus that.

Pure numpy; it never prints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from percopt_cli.control.bounds.contraction import unicycle_J
from percopt_cli.control.bounds.derive import Scales, scheduled_drift, z0_parts
from percopt_cli.control.bounds.freespace import curvature_radii, obstacle_kinds
from percopt_cli.control.bounds.recursion import switched_omega
from percopt_cli.control.bounds.theorem import BoundInputs
from percopt_cli.control.controller import Box
from percopt_cli.control.costs import QuadraticPhi
from percopt_cli.control.loop import ControlLoop
from percopt_cli.control.plant import Unicycle

__all__ = ["TubeCheck", "TubeFailure", "check_tube", "nominal_positions", "schedule_targets"]


@dataclass(frozen=True)
class TubeFailure:
    """The worst point of one check: where the tube leaves the region, and by how much."""

    check: str
    k: int
    obstacle: str
    value: float  # lower bound of the slack (or of the body's clearance), m
    needed: float

    def line(self, tau: float) -> str:
        return (f"tube check: at sample {self.k} (t = {self.k * tau:g} s) {self.check} can come within "
                f"{self.value:.4g} m of '{self.obstacle}' (needs >= {self.needed:.4g} m, short by "
                f"{self.needed - self.value:.4g} m); a smaller eps, a slower schedule or closer waypoints would "
                "shrink the tube there")


@dataclass(frozen=True)
class TubeCheck:
    """The tube's verdict: ``ok`` when every check holds at every sample; ``failures`` the worst of each check."""

    ok: bool
    bound: np.ndarray  # (K1,) the switched a priori bound on |z_k|
    omega: np.ndarray  # (K1, 2)
    radius: np.ndarray  # (K1,) the true position's radius around its best centre
    margins: dict[str, float]  # check -> smallest (value - needed) over samples and obstacles
    body_clearance: float  # the body's smallest guaranteed clearance, m
    failures: tuple[TubeFailure, ...] = ()
    max_held: int | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)
    balls: tuple[tuple[np.ndarray, np.ndarray], ...] = ()  # (centres (K1, 2), radii (K1,)) holding r_k

    def covers(self, points: np.ndarray) -> np.ndarray:
        """``(N,)`` whether each point lies in one of the true position's balls (at some sample)."""
        inside = np.zeros(points.shape[0], dtype=bool)
        for c, r in self.balls:
            ok = np.isfinite(r)
            d = np.linalg.norm(points[:, None] - c[None, ok], axis=-1)
            inside |= np.any(d <= r[None, ok], axis=1)
        return inside

    def lines(self, tau: float) -> list[str]:
        return [f.line(tau) for f in self.failures] + list(self.notes)

    def to_dict(self, tau: float) -> dict:
        return {"ok": self.ok, "max_held": self.max_held, "bound_max": float(np.max(self.bound)),
                "bound": [float(b) for b in self.bound], "radius": [float(r) for r in self.radius],
                "margins": self.margins, "body_clearance": self.body_clearance, "lines": self.lines(tau)}


def schedule_targets(loop: ControlLoop, K1: int) -> np.ndarray | None:
    """``(K1, 2)`` the time schedule's target at each sample (None: another schedule kind)."""
    sch = loop.schedule
    if sch.kind != "time":
        return None
    idx = np.zeros(1, dtype=np.int64)
    out = np.empty((K1, 2))
    for k in range(K1):
        idx = sch.update(idx, k * loop.tau, np.zeros((1, 2)))
        out[k] = sch.target(idx)[0]
    return out


def nominal_positions(loop: ControlLoop, targets: np.ndarray) -> np.ndarray:
    """``(K1, 2)`` ``p_k = H u_bar_k + c``: the box-constrained optimum of each target without the barrier."""
    from scipy.optimize import lsq_linear

    H, c = loop.plant.output_map(0.0)
    m = H.shape[1]
    phi = loop.cost.phi
    w = float(phi.weight) if isinstance(phi, QuadraticPhi) else 0.0
    t_phi = phi.target if isinstance(phi, QuadraticPhi) and phi.target is not None else np.zeros(m)
    lo, hi = (loop.uc.lower, loop.uc.upper) if isinstance(loop.uc, Box) else (-np.inf, np.inf)
    cache: dict[tuple[float, float], np.ndarray] = {}
    out = np.empty_like(targets)
    for k, r_d in enumerate(targets):
        key = (float(r_d[0]), float(r_d[1]))
        if key not in cache:
            A = np.vstack([H, math.sqrt(w) * np.eye(m)]) if w > 0 else H
            b = np.concatenate([r_d - c, math.sqrt(w) * t_phi]) if w > 0 else r_d - c
            u = lsq_linear(A, b, bounds=(lo, hi), tol=1e-12, lsmr_tol="auto").x
            cache[key] = H @ u + c
        out[k] = cache[key]
    return out


def _start(loop: ControlLoop, inp: BoundInputs, sc: Scales, eps_r: float, max_held: int | None
           ) -> tuple[np.ndarray, np.ndarray | None, float]:
    """The nominal start position, ``omega_0``'s bound and the start spread (position).

    A hand-given ``z0`` gives :func:`~.recursion.omega0_box`; a derived one its two parts
    (:func:`~.derive.z0_parts`: ``omega_0 <= (|u_0 - u*_0|, sqrt d2 (|x_0 - x*_0| + l_hu |u_0 - u*_0|))``),
    with a hold at ``k = 0`` (``max_held >= 1``) or a predicted first step (``max_held = 0``) covered.
    """
    x0 = loop.plant.default_x0(loop.start, loop.u0)
    r0 = loop.plant.position(x0[None])[0]
    if not inp.sources.get("z0", "").startswith("derived"):
        return r0, None, inp.z0 * sc.c_norm
    H, c = loop.plant.output_map(0.0)
    e_r = eps_r
    _, _, rho_r, _ = z0_parts(loop, sc, e_r)
    if max_held is not None:
        e_r = max(e_r, float(np.linalg.norm(H @ loop.u0 + c - r0)) + rho_r)
    dx, du, rho_r, _ = z0_parts(loop, sc, e_r, held0=max_held is not None and max_held >= 1)
    return r0, np.array([du, math.sqrt(inp.d2) * (dx + inp.l_hu * du)]), rho_r


def _lens_lower(S: tuple[np.ndarray, np.ndarray], U: np.ndarray, motion: np.ndarray, W: np.ndarray, kappa: float,
                tau: float, n: int = 16) -> np.ndarray:
    """The unicycle's path on ``[t_k, t_k+1)``: ``(K1, M)`` lower bound of its own slack.

    With ``u_k`` held, ``|r(t_k + s) - u_k| <= exp(-J(kappa s)) W_k`` (the worst heading) and the
    speed is at most ``kappa |u_k - r| <= kappa W_k``, so ``|r(t_k + s) - r_k| <= kappa s W_k``: the
    path lies in the lens of the two balls. On ``[s_j, s_j+1]`` both radii are bounded by their
    value at one end (``J`` is non-decreasing), so a grid of ``n`` steps is a bound, not a sample.
    ``u_k`` lies within ``U_k`` of ``p_k``, ``r_k`` within ``motion_k`` of ``p_k-1``.
    """
    s = np.linspace(0.0, tau, n + 1)
    c = np.exp(-np.array([unicycle_J(kappa * x) for x in s]))
    out = np.full(S[0].shape, np.inf)
    for j in range(n):
        near_u = S[0] - (U + c[j] * W)[:, None]
        near_r = S[1] - (motion + kappa * s[j + 1] * W)[:, None]
        out = np.minimum(out, np.maximum(near_u, near_r))
    return out


def _slack(loop: ControlLoop, y: np.ndarray, at: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``(N, M)`` slack of the points ``y`` in ``F`` built at ``at``."""
    geo = loop.scene.obstacle_geometry(at, t)
    a, b = geo.halfplanes(loop.margin)
    return b - np.einsum("nmj,nj->nm", a, y)


def _self_slack(loop: ControlLoop, c: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``(N, M)`` slack ``s(c; c) = d(c) - margin`` of each centre in its own ``F``."""
    return _slack(loop, c, c, t)


def _lag(a: np.ndarray) -> np.ndarray:
    """``a`` one sample later: ``a_{k-1}`` at ``k`` (``a_0`` at 0)."""
    return np.concatenate([a[:1], a[:-1]])


def _scan(checks: dict[str, tuple[np.ndarray, float, np.ndarray]], names: list[str]):
    """Each check's smallest slack over its samples and obstacles against what it needs:
    ``(failures, margins)``, a failure naming the sample and the obstacle."""
    failures, margins = [], {}
    for what, (val, need, mask) in checks.items():
        if val.shape[-1] == 0:
            margins[what] = math.inf
            continue
        v = np.where(mask[:, None], val, np.inf)
        k, i = np.unravel_index(int(np.argmin(v)), v.shape)
        margins[what] = float(v[k, i] - need)
        if not v[k, i] >= need:
            failures.append(TubeFailure(what, int(k), names[i], float(v[k, i]), need))
    return failures, margins


def check_tube(loop: ControlLoop, inp: BoundInputs, sc: Scales, *, variant: str, eps_r: float, delta: float,
               vehicle_size: float, max_held: int | None, K1: int) -> TubeCheck | None:
    """Check the a priori tube of ``K1`` samples against the region ``delta`` (None: no time schedule)."""
    targets = schedule_targets(loop, K1)
    drift = scheduled_drift(loop, sc, inp.mu, K1)
    if targets is None or drift is None:
        return None
    if not inp.sources.get("drift", "").startswith("derived"):
        drift = np.full(K1, inp.drift)  # a drift given by hand (or measured) bounds every sample's
    p = nominal_positions(loop, targets)
    r0, omega0, rho_r = _start(loop, inp, sc, eps_r, max_held)
    omega, bound = switched_omega(inp, variant, drift, max_held, omega0)
    t = np.arange(K1) * loop.tau
    cn, dH = sc.c_norm, sc.dH
    ushift = dH * sc.barrier_grad / inp.mu if sc.barrier_grad else 0.0
    pshift = dH * ushift
    sd1, st = math.sqrt(inp.d1), math.sqrt(inp.tau * inp.sigma_w)
    w1, w2 = omega[:, 0], omega[:, 1]
    xerr = w2 / sd1 + inp.l_hu * w1
    U = dH * (w1 + ushift)  # h(u_k) around p_k

    motion = _lag(U) + cn * (inp.e * _lag(w2) + st) / sd1  # r_k around p_{k-1}: |x_k - h(u_k-1)| <= (e W + st) / sqrt d1
    motion[0] = rho_r  # r_0 around the nominal start
    R = cn * xerr + pshift
    r_balls = [(0, R), (1, motion)]
    between = [(0, cn * (xerr + inp.beta) + pshift), (0, U + cn * (w2 + st) / sd1 + cn * inp.h_shift)]
    hat = [(i, r + eps_r) for i, r in r_balls]
    pm1 = np.concatenate([r0[None], p[:-1]])
    centres = (p, pm1)
    S = (_self_slack(loop, p, t), _self_slack(loop, pm1, t))  # (K1, M) each, obstacles at t_k
    cross = {(i, j): _slack(loop, centres[j], centres[i], t) for i in (0, 1) for j in (0, 1)}  # s(c_i; c_j)
    gap = np.linalg.norm(p - pm1, axis=-1)
    enclosure = obstacle_kinds(loop.scene)[None]
    rho0 = curvature_radii(loop.scene)[None]

    def self_lower(balls) -> np.ndarray:
        return np.max([S[i] - r[:, None] for i, r in balls], axis=0)

    def pair_lower(pts, qs) -> np.ndarray:
        """Slack of ``y in B(c_i, rp)`` in ``F(q)``, ``q in B(c_j, rq)``: the normal ``a(q)`` turns by at most
        ``rq / (d(c_j) - rq + rho0)`` (keep-out convex); inside the enclosure every wall's line is at least
        as far as the nearest wall, so ``s(y; q) >= s(y; y)``."""
        out = []
        for i, rp in pts:
            for j, rq in qs:
                dist = gap[:, None] if i != j else 0.0
                rq2, rp2 = rq[:, None], rp[:, None]
                d_lo = S[j] + loop.margin - rq2 + rho0
                with np.errstate(divide="ignore", invalid="ignore"):
                    turn = np.where(d_lo > 0, rq2 / np.where(d_lo > 0, d_lo, 1.0), np.inf)
                fine = cross[(i, j)] - 2 * rq2 - rp2 - np.minimum(turn, 2.0) * (dist + rp2 + rq2)
                fine = np.where(enclosure, -np.inf, fine)  # the enclosure's normal jumps: no turn bound
                crude = S[j] - 2 * rq2 - rp2 - dist
                own = np.where(enclosure, S[i] - rp2, -np.inf)
                out.append(np.maximum(np.maximum(fine, crude), own))
        return np.max(out, axis=0)

    checks: dict[str, tuple[np.ndarray, float, np.ndarray]] = {}
    step = np.arange(K1) > 0  # samples with a previous one
    checks["the segment [r_k, x_hat_k] (each point in its own F_k)"] = (self_lower(hat), delta, np.ones(K1, bool))
    checks["h(u*_k) in F(r_k)"] = (pair_lower([(0, np.full(K1, pshift))], r_balls), delta, np.ones(K1, bool))
    checks["h(u_k-1) in F(r_k)"] = (pair_lower([(1, _lag(U))], r_balls), delta, step)
    checks["h(u*_k-1) in F(r_k) (the drift)"] = (pair_lower([(1, np.full(K1, pshift))], r_balls), delta, step)
    if max_held is not None:
        hull = [(1, np.maximum(_lag(U), motion))]
        checks["the predicted step's [r_k, h(u_k-1)] (own F_k)"] = (self_lower(hull), delta, step)
    body = vehicle_size / math.sqrt(2)
    d_r = self_lower(r_balls) + loop.margin - body
    d_b = self_lower(between)
    if isinstance(loop.plant, Unicycle) and inp.sigma_w == 0 and inp.unicycle_kappa is not None:
        d_b = np.maximum(d_b, _lens_lower(S, U, motion, w2, float(loop.plant.kappa), loop.tau))
    d_b = d_b + loop.margin - body
    checks["the vehicle's body (corners) at r_k"] = (d_r, 0.0, np.ones(K1, bool))
    checks["the vehicle's body (corners) between samples"] = (d_b, 0.0, np.ones(K1, bool))
    failures, margins = _scan(checks, [o.name or f"obstacle {i}" for i, o in enumerate(loop.scene.config.obstacles)])
    body_clear = float(min(np.min(d_r, initial=math.inf), np.min(d_b, initial=math.inf)))
    radius = np.minimum(R, motion)
    return TubeCheck(ok=not failures and bool(np.all(np.isfinite(bound))), bound=bound, omega=omega, radius=radius,
                     margins=margins, body_clearance=body_clear, failures=tuple(failures), max_held=max_held,
                     balls=((p, R), (pm1, motion)))

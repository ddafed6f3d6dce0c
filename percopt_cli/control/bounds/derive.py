"""Theorem 1's constants derived from the built loop (``percopt bounds --derive``; docs/theory.md).

:func:`derive_constants` takes the :class:`~percopt_cli.control.loop.ControlLoop` of an
experiment (plant, cost, ``U_c``, ``u_{-1}``, schedule, scene, ``tau``, ``eta``) and derives,
in named steps, the plant's Lyapunov and Lipschitz constants (:func:`lti_constants`,
:func:`unicycle_constants`), how the free space moves with the estimate
(:func:`perception_constants`: ``l_F``, ``l_self``, ``jump``), the perception bound ``eps``
(:func:`eps_constant`), the drift of the optimum (:func:`drift_constant`) and ``|z_0|``
(:func:`z0_constant`). Each value comes with a source string, and every one is valid on the
region :class:`~percopt_cli.control.bounds.region.Region` states (every slack the recursion uses
at least ``bounds.delta``, all headings, ``U_c``), which ``--log`` checks on a run.
:func:`resolve_inputs` merges them with the constants given by hand.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from percopt_cli.control.bounds.contraction import unicycle_J
from percopt_cli.control.bounds.eps import EpsSpec
from percopt_cli.control.bounds.freespace import freespace_constants
from percopt_cli.control.bounds.report import drift_from_u_star
from percopt_cli.control.bounds.theorem import (
    CONSTANT_NAMES,
    PERCEPTION_NAMES,
    BoundInputs,
    spectral_norm,
)
from percopt_cli.control.controller import Box
from percopt_cli.control.costs import QuadraticPhi
from percopt_cli.control.loop import ControlLoop
from percopt_cli.control.plant import LTI, PythonPlant, Unicycle
from percopt_cli.core.errors import ConfigError, DataError

__all__ = ["derive_constants", "resolve_inputs", "lti_constants", "unicycle_constants", "eps_constant",
           "drift_constant", "z0_constant", "z0_parts", "missing_log_fields", "perception_constants", "scheduled_drift",
           "Scales", "scales", "loop_scales"]


@dataclass(frozen=True)
class Scales:
    """What the plant's derivation hands to the later steps: the cost's curvature and the output map."""

    l_psi: float  # Lipschitz constant of grad psi on the region
    src_psi: str
    lam0: float  # barrier weight at k = 0 (0 without the barrier)
    w_phi: float  # phi's weight
    delta: float  # the region's slack
    n_con: int  # constraints M
    eps_scale: float = 1.0  # position error -> state units (1 / |C|)
    c_norm: float = 1.0  # |C|
    dH: float = 1.0  # |H|
    shift: float = 0.0  # |H^T C A^-1 E| tau sup|w'| (the optimum's motion from a varying w)
    h_shift: float = 0.0  # |A^-1 E| tau sup|w'| (h's motion between samples)

    @property
    def barrier_grad(self) -> float:
        """``sup |lambda_k sum_i a_i / s_i| <= lambda0 M / delta`` on the region (position units)."""
        return self.lam0 * self.n_con / self.delta if self.lam0 > 0 else 0.0


def scales(loop: ControlLoop, delta: float) -> Scales:
    cost = loop.cost
    lam0 = float(cost.lambda0) if cost.psi.barrier else 0.0
    M_con = loop.scene.n_obstacles
    w_phi = float(cost.phi.weight) if isinstance(cost.phi, QuadraticPhi) else 0.0
    l_psi = 1.0 + lam0 * M_con / delta ** 2
    src_psi = (f"1 + lambda0 M / delta^2 = 1 + {lam0:g} * {M_con} / {delta:g}^2 (barrier Hessian where every "
               "slack is >= bounds.delta)") if lam0 > 0 else "1 (quadratic psi: Hessian I)"
    return Scales(l_psi=l_psi, src_psi=src_psi, lam0=lam0, w_phi=w_phi, delta=float(delta), n_con=M_con)


def _w_rate(dist) -> float:
    """``sup |w'| <= 2 pi f |amplitude|`` of a sinusoidal drift (0 otherwise)."""
    if dist.kind != "sinusoidal":
        return 0.0
    return 2 * math.pi * float(dist.frequency) * float(np.linalg.norm(dist.amplitude))


def lti_constants(loop: ControlLoop, sc: Scales) -> tuple[dict[str, float], dict[str, str], Scales]:
    """``x' = A x + B u + E w``, ``r = C x``: ``A^T P + P A = -I``, ``V = (x - h)^T P (x - h)`` (docs/theory.md)."""
    from scipy.linalg import solve_continuous_lyapunov

    p: LTI = loop.plant
    A, B, C, E = p.A, p.B, p.C, p.E
    n = A.shape[0]
    P = solve_continuous_lyapunov(A.T, -np.eye(n))
    P = (P + P.T) / 2
    ev = np.linalg.eigvalsh(P)
    AinvB = np.linalg.solve(A, B)
    H = -C @ AinvB
    nC = float(spectral_norm(C))
    sv = np.linalg.svd(H, compute_uv=False)
    smin = float(sv[-1]) if H.shape[1] <= H.shape[0] else 0.0
    w_rate = _w_rate(p.disturbance)
    varying = w_rate > 0 and np.any(E != 0)
    g = float(spectral_norm(P @ np.linalg.solve(A, E))) if E.size else 0.0
    vals = {"d1": float(ev[0]), "d2": float(ev[-1]), "d3": (0.5 if varying else 1.0) / float(ev[-1]),
            "sigma_w": 2 * g * g * w_rate ** 2 if varying else 0.0, "l_hu": float(spectral_norm(AinvB)),
            "l_x": nC ** 2 * sc.l_psi, "mu": sc.w_phi + smin ** 2, "l_u": sc.w_phi}
    src = {
        "d1": "derived: lambda_min(P), A^T P + P A = -I (Q = I)",
        "d2": "derived: lambda_max(P), A^T P + P A = -I (Q = I)",
        "d3": ("derived: lambda_min(Q) / (2 lambda_max(P)) (half the decay pays for the varying w)"
               if varying else "derived: lambda_min(Q) / lambda_max(P), Q = I"),
        "sigma_w": (f"derived: 2 |P A^-1 E|^2 sup|w'|^2 with sup|w'| <= 2 pi f |amplitude| = {w_rate:.4g}"
                    if varying else "derived: 0 (w is constant)"),
        "l_hu": "derived: |A^-1 B| (Lipschitz constant of h)",
        "l_x": f"derived: |C|^2 l_psi, l_psi = {sc.src_psi}",
        "mu": "derived: w_phi + sigma_min(H)^2, H = C (-A^-1 B) (Hessian of the cost in u)",
        "l_u": "derived: phi's weight" if sc.w_phi else "derived: 0 (phi = 0)",
    }
    AinvE = np.linalg.solve(A, E) if E.size else np.zeros((n, 0))
    shift = float(spectral_norm(H.T @ C @ AinvE)) * w_rate * loop.tau if E.size else 0.0
    h_shift = float(spectral_norm(AinvE)) * w_rate * loop.tau if E.size else 0.0
    sc = replace(sc, eps_scale=1.0 / nC if nC > 0 else 1.0, c_norm=nC, dH=float(spectral_norm(H.T)) if H.size else 0.0,
                 shift=shift, h_shift=h_shift)
    return vals, src, sc


def unicycle_constants(loop: ControlLoop, sc: Scales, names: Sequence[str]
                       ) -> tuple[dict[str, float], dict[str, str], list[str]]:
    """The stabilized unicycle: ``V = |r - u|^2``, the worst-heading contraction ``J(kappa tau)``, ``H = I``."""
    p: Unicycle = loop.plant
    kappa, tau = float(p.kappa), loop.tau
    J = unicycle_J(kappa * tau)
    vals: dict[str, float] = {"d1": 1.0, "d2": 1.0}
    src = {"d1": "derived: unicycle, V = |r - u|^2", "d2": "derived: unicycle, V = |r - u|^2"}
    problems = []
    if J <= 0:
        problems.append(
            f"bounds.constants.d3: the unicycle's worst-heading contraction J(kappa tau) = 0 at kappa tau = "
            f"{kappa * tau:.3g}: it certifies nothing; give d3 by hand")
    else:
        vals["d3"] = 2 * J / tau
        src["d3"] = (f"derived: equivalent 2 J(kappa tau) / tau with J({kappa * tau:.4g}) = {J:.6g}, "
                     f"c_w = exp(-J) = {math.exp(-J):.6g} (worst heading)")
    dist = p.disturbance
    if dist.kind == "none" or not np.any(dist.amplitude != 0):
        vals["sigma_w"], src["sigma_w"] = 0.0, "derived: 0 (no disturbance)"
    elif "sigma_w" in names:
        problems.append(
            "bounds.constants.sigma_w: no derivation for a unicycle with a disturbance (the drift also "
            "changes the heading dynamics behind J); give sigma_w by hand")
    vals.update(l_hu=1.0, l_x=sc.l_psi, mu=1.0 + sc.w_phi, l_u=sc.w_phi)
    src.update(l_hu="derived: unicycle, h_u(u) = u", l_x=f"derived: {sc.src_psi}",
               mu="derived: 1 + w_phi (psi's Hessian >= I, H = I)",
               l_u="derived: phi's weight" if sc.w_phi else "derived: 0 (phi = 0)")
    return vals, src, problems


PLANT_CONSTANTS = ("d1", "d2", "d3", "l_hu", "sigma_w")
"""The plant's own constants a python plant may give in ``constants()``."""


def python_constants(loop: ControlLoop, sc: Scales, names: Sequence[str]
                     ) -> tuple[dict[str, float], dict[str, str], Scales, list[str]]:
    """A user's plant: its ``constants()`` give the plant's part; the cost's part follows from ``H``.

    ``mu = w_phi + sigma_min(H)^2`` and ``l_x = l_r^2 l_psi`` (``l_r``: the Lipschitz constant of
    the position map, 1 unless ``constants()`` says otherwise), as for an LTI plant.
    """
    from dataclasses import replace

    given = loop.plant.constants()
    H, _ = loop.plant.output_map(0.0)
    sv = np.linalg.svd(H, compute_uv=False)
    smin = float(sv[-1]) if H.shape[1] <= H.shape[0] else 0.0
    l_r = float(given.get("l_r", 1.0))
    vals = {k: float(given[k]) for k in PLANT_CONSTANTS if k in given}
    src = {k: "plant: constants() of plant.factory" for k in vals}
    vals.update(mu=sc.w_phi + smin ** 2, l_x=l_r ** 2 * sc.l_psi, l_u=sc.w_phi)
    src.update(mu="derived: w_phi + sigma_min(H)^2 (H from the plant)",
               l_x=f"derived: l_r^2 l_psi with l_r = {l_r:g}, l_psi = {sc.src_psi}",
               l_u="derived: phi's weight" if sc.w_phi else "derived: 0 (phi = 0)")
    problems = [f"bounds.constants.{k}: the python plant gives no {k} (its constants() lacks it); give it by "
                f"hand or return it from constants()" for k in PLANT_CONSTANTS if k in names and k not in vals]
    return vals, src, replace(sc, eps_scale=1.0 / l_r if l_r > 0 else 1.0, c_norm=l_r, dH=float(spectral_norm(H))), problems


def eps_constant(perception, eps: EpsSpec | None, eps_scale: float) -> tuple[EpsSpec | None, float | None, str,
                                                                            list[str]]:
    """The perception bound: ``eps`` (a model's, by kind) else 0 (exact) or ``noise`` (bounded); in state units.

    Returns ``(spec, value, source, problems)``; ``value`` is ``spec.value * eps_scale``.
    """
    if eps is None:
        if perception.kind == "exact":
            eps = EpsSpec(0.0, "sup", "derived: 0 (perception.kind exact)", what="estimator")
        elif perception.kind == "noisy" and perception.noise_kind in ("bounded", "bias"):
            eps = EpsSpec(float(perception.noise), "sup", f"derived: perception.noise ({perception.noise_kind})",
                          what="estimator")
        elif perception.kind == "noisy":
            return None, None, "", ["bounds.constants.eps: gaussian perception noise has no bound; give eps by hand"]
        else:
            return None, None, "", [f"bounds.constants.eps: perception.kind {perception.kind} needs --model MODEL_DIR "
                                    "(its model.json calibration) or eps by hand"]
    src = eps.source + (" / |C| (position error in state units)" if eps_scale != 1.0 else "")
    return eps, eps.value * eps_scale, src, []


def perception_constants(loop: ControlLoop, sc: Scales) -> tuple[dict[str, float], dict[str, str]]:
    """``l_F``, ``l_self`` and ``jump`` of the scene's free space (:mod:`.freespace`), in state units.

    ``r = C x``: the gradient in ``x`` is ``C^T grad psi(C x)``, so ``l_F`` and ``l_self`` scale
    as ``l_x`` (``|C|^2``) and ``jump`` as a gradient (``|C|``).
    """
    fs = freespace_constants(loop.scene, loop.margin, sc.lam0, sc.delta)
    c2 = sc.c_norm ** 2
    note = f" x |C|^2 = {c2:.4g}" if sc.c_norm != 1.0 else ""
    vals = {"l_F": fs.l_F * c2, "l_self": fs.l_self * c2, "jump": fs.jump * sc.c_norm}
    src = {"l_F": fs.sources["l_F"] + note, "l_self": fs.sources["l_self"] + note,
           "jump": fs.sources["jump"] + (f" x |C| = {sc.c_norm:.4g}" if sc.c_norm != 1.0 else "")}
    return vals, src


def drift_constant(loop: ControlLoop, sc: Scales, mu: float, log: Mapping[str, np.ndarray] | None
                   ) -> tuple[float | None, str]:
    """``sup_k |u*_{k+1} - u*_k|``: measured in a log, else derived from the schedule and the barrier.

    The problem ``k`` is ``mu``-strongly convex on ``U_c``, so ``|u*_k - u*_{k-1}| <= |grad f_k(u) -
    grad f_{k-1}(u)| / mu`` at ``u = u*_{k-1}``: ``|H|`` times the waypoint's jump plus the barrier
    terms of both problems, each at most ``lambda0 M / delta`` where ``h(u*_{k-1})`` keeps a slack
    ``>= delta`` in both ``F_{k-1}`` and ``F_k`` (the region), plus a varying ``w``'s shift.
    """
    if log is not None and log.get("u_star") is not None:
        return drift_from_u_star(log["u_star"]), "log: sup |u*_{k+1} - u*_k|"
    if mu <= 0:
        return None, ""
    wp = loop.schedule.waypoints
    jump = float(np.max(np.linalg.norm(np.diff(wp, axis=0), axis=-1))) if len(wp) > 1 else 0.0
    bar = 2 * sc.barrier_grad
    src = (f"derived: (|H| (max |r_d,i+1 - r_d,i| + 2 lambda0 M / delta) + shift) / mu = ({sc.dH:.4g} ({jump:.4g} + "
           f"{bar:.4g}) + {sc.shift:.4g}) / {mu:.4g} (valid where h(u*_k-1) keeps slack >= delta in F_k-1 and F_k)")
    return (sc.dH * (jump + bar) + sc.shift) / mu, src


def scheduled_drift(loop: ControlLoop, sc: Scales, mu: float, K1: int) -> np.ndarray | None:
    """The a priori drift at each sample ``(K1,)`` of a time schedule (None: another kind, or ``mu = 0``).

    As :func:`drift_constant`, with the waypoint's jump only where the schedule switches and the
    barrier's weights ``lambda_{k-1} + lambda_k`` of the two samples.
    """
    sch = loop.schedule
    if sch.kind != "time" or mu <= 0:
        return None
    idx = np.zeros(1, dtype=np.int64)
    targets = np.empty((K1, 2))
    for k in range(K1):
        idx = sch.update(idx, k * loop.tau, np.zeros((1, 2)))
        targets[k] = sch.target(idx)[0]
    jumps = np.zeros(K1)
    jumps[1:] = np.linalg.norm(np.diff(targets, axis=0), axis=-1)
    lam = loop.cost.lam(np.arange(K1)) if sc.lam0 > 0 else np.zeros(K1)
    bar = np.zeros(K1)
    bar[1:] = (lam[1:] + lam[:-1]) * sc.n_con / sc.delta
    return (sc.dH * (jumps + bar) + sc.shift) / mu


def _z0_from_log(log: Mapping[str, np.ndarray] | None) -> float | None:
    if log is None or log.get("z_norm") is None:
        return None
    z = np.asarray(log["z_norm"], dtype=np.float64)[..., 0]
    z = z[np.isfinite(z)]
    return float(z.max()) if z.size else None


def _spread(loop: ControlLoop, sc: Scales) -> tuple[float, float]:
    """How far an episode's start may be from the nominal one: ``(state, position)`` norms."""
    pos = float(loop.start_spread[0])
    if isinstance(loop.plant, Unicycle):
        return pos, pos
    return pos * math.sqrt(loop.plant.n), pos * math.sqrt(loop.plant.n) * sc.c_norm


def z0_constant(loop: ControlLoop, sc: Scales, eps_r: float, held0: bool = False) -> tuple[float, str]:
    """``|z_0|`` over every episode's start (:func:`z0_parts`): ``hypot(|x_0 - x*_0|, |u_0 - u*_0|)``."""
    dx, du, _, text = z0_parts(loop, sc, eps_r, held0)
    return math.hypot(dx, du), text


def z0_parts(loop: ControlLoop, sc: Scales, eps_r: float, held0: bool = False) -> tuple[float, float, float, str]:
    """``|z_0|`` over every episode's start: the nominal start's error plus what the barrier, spread and estimate move.

    Nominal: ``u_0`` one gradient step from ``u_{-1}`` at the start, ``u*_0`` the box-constrained
    optimum for the first waypoint, both without the barrier. The barrier moves ``u*_0`` by at
    most ``rho_b = |H| lambda0 M / (delta mu)`` (sensitivity of a ``mu``-strongly convex problem;
    ``h(u*_0)`` keeps slack ``>= delta``), a start within ``simulation.start_spread`` moves the
    state by ``rho_x`` (position ``rho_r``), and the step sees ``x_hat_0`` within ``eps + rho_r`` of
    the nominal start and the barrier's gradient ``<= lambda0 M / delta``. ``held0``: the step at
    ``k = 0`` may be held (``u_0 = u_{-1}``, perception.max_held), so ``|u_0 - u*_0|`` also covers that.
    Returns ``(|x_0 - x*_0|, |u_0 - u*_0|, rho_r, source)`` with ``rho_r`` the start spread in position.
    """
    from scipy.optimize import lsq_linear

    if not isinstance(loop.uc, Box):
        raise ConfigError("bounds.constants.z0: no derivation with a polygon U_c; give z0 by hand "
                          "(or pass --log to read it from a run)")
    lo, hi = loop.uc.lower, loop.uc.upper
    plant = loop.plant
    m = plant.m
    r_d = loop.schedule.waypoints[0]
    phi = loop.cost.phi
    t_phi = phi.target if isinstance(phi, QuadraticPhi) else np.zeros(m)
    H, c = plant.output_map(0.0)  # the steady position is H u + c
    u_prev = loop.u0
    x0 = plant.default_x0(loop.start, u_prev)
    r0 = plant.position(x0[None])[0]
    w_phi = sc.w_phi
    # u*_0 without the barrier: min w/2 |u - t|^2 + 1/2 |H u + c - r_d|^2 over the box.
    Aq = np.vstack([H, math.sqrt(w_phi) * np.eye(m)]) if w_phi > 0 else H
    bq = np.concatenate([r_d - c, math.sqrt(w_phi) * t_phi]) if w_phi > 0 else r_d - c
    u_star = lsq_linear(Aq, bq, bounds=(lo, hi), tol=1e-12, lsmr_tol="auto").x
    grad = w_phi * (u_prev - t_phi) + H.T @ (r0 - r_d)
    u0 = np.clip(u_prev - loop.eta * grad, lo, hi)
    mu = 1.0 + w_phi if isinstance(plant, Unicycle) else None
    if mu is None:
        sv = np.linalg.svd(H, compute_uv=False)
        mu = w_phi + (float(sv[-1]) ** 2 if H.shape[1] <= H.shape[0] else 0.0)
    rho_x, rho_r = _spread(loop, sc)
    rho_b = sc.dH * sc.barrier_grad / mu if (sc.barrier_grad and mu > 0) else (0.0 if not sc.barrier_grad else math.inf)
    x_star = plant.steady_state(u_star[None], 0.0, x0[None])[0]
    dx = float(plant.state_error(x0[None], x_star[None])[0]) + rho_x + rho_b * float(spectral_norm(_state_map(plant)))
    du = (float(np.linalg.norm(u0 - u_star)) + rho_b
          + loop.eta * float(spectral_norm(H)) * (eps_r + rho_r + sc.barrier_grad))
    if held0:
        du = max(du, float(np.linalg.norm(u_prev - u_star)) + rho_b)
    return dx, du, rho_r, (
        f"derived: nominal start (u_0 one gradient step from u_-1, u*_0 the box-constrained optimum for the first "
        f"waypoint, no barrier), plus the barrier's shift of u*_0 ({rho_b:.3g}), the start spread ({rho_x:.3g}) and "
        f"eta |H| (eps + spread + lambda0 M / delta) for u_0")


def _state_map(plant) -> np.ndarray:
    """``dh/du``: the state's steady-state sensitivity (unicycle: the position, ``I``)."""
    if isinstance(plant, LTI):
        return np.linalg.solve(-plant.A, plant.B)
    return np.eye(plant.m)


def loop_scales(loop: ControlLoop, delta: float) -> Scales:
    """The :class:`Scales` of a loop (an LTI plant's output map included)."""
    sc = scales(loop, delta)
    if isinstance(loop.plant, LTI):
        sc = lti_constants(loop, sc)[2]
    elif isinstance(loop.plant, PythonPlant):
        sc = python_constants(loop, sc, ())[2]
    return sc


def derive_constants(loop: ControlLoop, *, delta: float, perception, eps: EpsSpec | None = None,
                     log: Mapping[str, np.ndarray] | None = None, given_eps: float | None = None,
                     names: Sequence[str] = CONSTANT_NAMES) -> tuple[dict[str, float], dict[str, str], float | None,
                                                                     Scales]:
    """Derive the constants ``names`` of a built loop; returns ``(values, sources, kappa, scales)``.

    lti (``x' = A x + B u + E w``, ``r = C x``): ``P`` solves ``A^T P + P A = -I`` (``Q = I``),
    ``V = (x - h)^T P (x - h)``: ``d1 = lambda_min(P)``, ``d2 = lambda_max(P)``,
    ``d3 = lambda_min(Q) / lambda_max(P)`` (halved when ``w`` varies, which buys
    ``sigma_w = 2 |P A^-1 E|^2 sup|w'|^2 / lambda_min(Q)``); ``l_hu = |A^-1 B|``,
    ``l_x = |C|^2 l_psi``, ``mu = w_phi + sigma_min(H)^2``, ``l_u = w_phi``, ``H = C (-A^-1 B)``.

    unicycle: ``d1 = d2 = 1``, ``d3 = 2 J(kappa tau) / tau`` (so ``c_w = exp(-J)``), ``l_hu = 1``,
    ``mu = 1 + w_phi``, ``l_x = 1 + lambda0 M / delta^2`` on the region where every slack is at
    least ``delta`` (``1`` without the barrier).

    ``l_F, l_self, jump`` from the scene (:func:`perception_constants`); ``eps`` from ``eps`` (a
    model's, by kind), else the ``perception`` section; ``drift`` and ``z0`` from ``log`` (keys
    ``u_star``, ``z_norm``) or derived. ``given_eps`` (a hand-given eps) enters the derived ``z0``.
    Raises :class:`ConfigError` for a constant with no derivation, naming what to give by hand.
    """
    sc = scales(loop, delta)
    kappa = None
    if isinstance(loop.plant, LTI):
        vals, src, sc = lti_constants(loop, sc)
        problems: list[str] = []
    elif isinstance(loop.plant, Unicycle):
        vals, src, problems = unicycle_constants(loop, sc, names)
        kappa = float(loop.plant.kappa)
    elif isinstance(loop.plant, PythonPlant):
        vals, src, sc, problems = python_constants(loop, sc, names)
    else:
        raise ConfigError(f"plant.kind: no derivation of Theorem 1's constants for {type(loop.plant).__name__}; "
                          "give bounds.constants.d1, d2, d3, mu, l_u, l_x, l_hu, sigma_w by hand")
    pv, ps = perception_constants(loop, sc)
    vals.update(pv)
    src.update(ps)
    if "eps" in names:
        _, value, s, more = eps_constant(perception, eps, sc.eps_scale)
        problems += more
        if value is not None:
            vals["eps"], src["eps"] = value, s
    drift, s = drift_constant(loop, sc, vals["mu"], log)
    if drift is not None:
        vals["drift"], src["drift"] = drift, s
    elif "drift" in names:
        problems.append("bounds.constants.drift: mu = 0, u* is not unique; give drift by hand")
    z0 = _z0_from_log(log)
    if z0 is not None:
        vals["z0"], src["z0"] = z0, "log: max over episodes of |z_0|"
    elif "z0" in names:
        eps_r = vals["eps"] / sc.eps_scale if "eps" in vals else float(given_eps or 0.0) / sc.eps_scale
        try:
            vals["z0"], src["z0"] = z0_constant(loop, sc, eps_r)
        except ConfigError as exc:
            problems.extend(exc.problems)
    for nm in names:
        if nm not in vals and not any(pr.startswith(f"bounds.constants.{nm}:") for pr in problems):
            problems.append(f"bounds.constants.{nm}: no derivation for this config; give it by hand")
    if problems:
        raise ConfigError(*problems)
    return {k: vals[k] for k in names}, {k: src[k] for k in names}, kappa, sc


def resolve_inputs(loop: ControlLoop, bounds, perception, derive: bool = False, eps: EpsSpec | None = None,
                   log: Mapping[str, np.ndarray] | None = None) -> BoundInputs:
    """The constants of the ``bounds`` section, the missing ones derived when ``derive``.

    Explicit values win; with ``derive`` the rest come from :func:`derive_constants` (each with
    its source). A log supplies the measured drift and ``|z_0|`` even without ``derive``, and
    ``eps`` (a model's, or the log's) fills ``eps``. Raises :class:`ConfigError` naming every
    missing constant.
    """
    given = bounds.constants.model_dump()
    names = CONSTANT_NAMES + PERCEPTION_NAMES
    values: dict[str, float | None] = {k: given.get(k) for k in names}
    sources = {k: "config: bounds.constants" for k, v in values.items() if v is not None}
    kappa, h_shift = None, 0.0
    if log is not None and not derive:
        if values["drift"] is None and log.get("u_star") is not None:
            values["drift"], sources["drift"] = drift_from_u_star(log["u_star"]), "log: sup |u*_{k+1} - u*_k|"
        if values["z0"] is None and (z0 := _z0_from_log(log)) is not None:
            values["z0"], sources["z0"] = z0, "log: max over episodes of |z_0|"
    missing = [k for k, v in values.items() if v is None]
    if derive and missing:
        _region_contradictions(loop, bounds.delta, perception, values, missing)
        dv, ds, kappa, sc = derive_constants(loop, delta=bounds.delta, perception=perception, eps=eps, log=log,
                                             given_eps=values["eps"], names=missing)
        values.update(dv)
        sources.update(ds)
        h_shift = sc.h_shift
        if "d3" not in missing:
            kappa = None  # d3 given by hand: an exponential contraction.
    elif "eps" in missing and eps is not None:
        values["eps"], sources["eps"] = eps.value, eps.source
    return BoundInputs.from_mapping(values, tau=loop.tau, eta=loop.eta, sources=sources, unicycle_kappa=kappa,
                                    h_shift=h_shift)


REGION_LOWER = ("l_x", "l_F", "l_self", "jump")
"""Constants that only grow as the slacks shrink: a given value below the derived one holds on a smaller region."""


def _region_contradictions(loop: ControlLoop, delta: float, perception, values: Mapping[str, float | None],
                           missing: Sequence[str]) -> None:
    """ConfigError where a given region constant is valid only on a region narrower than ``bounds.delta``.

    The derived constants (``missing``) hold on ``{every slack >= delta}``; a hand-given ``l_x``
    (``l_F``, ``l_self``, ``jump``) below the derived value there holds only where the slacks are
    larger, so the two sets of constants describe different regions: both are named.
    """
    given = [k for k in REGION_LOWER if values.get(k) is not None]
    on_region = [k for k in missing if k in REGION_LOWER + ("drift", "z0")]
    if not given or not on_region:
        return
    try:
        dv, _, _, _ = derive_constants(loop, delta=delta, perception=perception, names=given)
    except ConfigError:
        return
    sc = scales(loop, delta)
    problems = []
    for k in given:
        v, d = float(values[k]), float(dv[k])
        if v < d * (1 - 1e-12):
            where = ""
            if k == "l_x" and sc.lam0 > 0 and v > 1:
                where = f" (it holds where every slack is >= {math.sqrt(sc.lam0 * sc.n_con / (v - 1)):.4g} m)"
            problems.append(f"bounds.constants.{k} = {v:g} contradicts the region of the derived "
                            f"{', '.join(on_region)}: on bounds.delta = {delta:g} m the derivation gives {k} = {d:.6g}"
                            f"{where}; give {k} >= {d:.6g} or a larger bounds.delta")
    if problems:
        raise ConfigError(*problems)


def missing_log_fields(path, what: str) -> DataError:
    """The error for a run log lacking a field the bound comparison needs."""
    return DataError(f"{path}: {what}; --log needs a run.mcap written by percopt simulate")

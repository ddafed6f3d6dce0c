"""Checked assumptions: the region a derivation is valid on, and what a run did (``percopt bounds --log``).

Every constant :mod:`.derive` gives is valid on a region: the unicycle's ``l_x = 1 + lambda0 M /
delta^2`` only where every slack the argument uses is at least ``delta``, ``c_w`` for every
heading, ``z0`` and the drift inside the input box. The recursion of Theorem 1 uses, at the
step into sample ``k`` (``k >= 1``), with ``F = F(r_k)`` built at the true position and
``h(u) = H u + c`` the steady position:

* the gradient step's contraction ``c_P``: ``F``'s Hessian on the segment ``[h(u_{k-1}), h(u*_k)]``;
* the state term ``l_x |r_k - h(u_{k-1})|``: the segment ``[r_k, h(u_{k-1})]``;
* the perception term ``l_e |x_hat_k - r_k|``: ``r -> grad psi(r; F(r))`` on ``[r_k, x_hat_k]``;
* a derived drift: the problems ``k - 1`` and ``k`` compared at ``u*_{k-1}``.

For a fixed ``F`` the slack ``b - a^T r`` is affine in ``r``, so a segment's smallest slack is at
an end; along ``[r_k, x_hat_k]`` (``F`` moves) the slack is 1-Lipschitz, so it is at least
``(s(r_k) + s(x_hat_k) - |x_hat_k - r_k|) / 2``. :func:`run_geometry` computes every one of
these slacks for every sample of a run; :func:`violations` lists the assumptions a run broke;
:func:`run_constants` gives the constants over the region the run visited.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from percopt_cli.control.bounds.freespace import curvature_radii, obstacle_kinds
from percopt_cli.control.controller import step
from percopt_cli.control.loop import ControlLoop, into_free_space

__all__ = ["RunArrays", "RunGeometry", "Violation", "run_geometry", "violations", "run_constants",
           "skipped_steps", "step_modes", "longest_runs", "Region", "RunConstants"]


@dataclass(frozen=True)
class RunArrays:
    """The perception loop of a run, as ``percopt bounds --log`` needs it (``E`` episodes, ``K + 1`` samples)."""

    t: np.ndarray  # (K1,)
    r: np.ndarray  # (E, K1, 2) true position
    x_hat: np.ndarray  # (E, K1, 2)
    u: np.ndarray  # (E, K1, m)
    u_star: np.ndarray  # (E, K1, m)
    z_norm: np.ndarray  # (E, K1)
    waypoint: np.ndarray  # (E, K1) int
    alive: np.ndarray  # (E, K1) bool
    fault: np.ndarray  # (E, K1) bool
    optimum_ok: np.ndarray  # (E, K1) bool
    lam: np.ndarray  # (K1,) barrier weight lambda_k
    x_err: np.ndarray | None = None  # (E, K1) |x_k - x*_k| (state part of z)
    dense_t: np.ndarray | None = None
    dense_x: np.ndarray | None = None  # (L, K*substeps+1, n)

    @property
    def e(self) -> np.ndarray:
        """``(E, K1)`` the perception error ``|x_hat_k - r_k|``."""
        return np.linalg.norm(self.x_hat - self.r, axis=-1)

    @property
    def live(self) -> np.ndarray:
        """``(E, K1)`` samples of a living episode with finite values."""
        return self.alive & np.isfinite(self.z_norm) & np.all(np.isfinite(self.x_hat), axis=-1)

    @property
    def valid(self) -> np.ndarray:
        """``(E, K1)`` the samples the recursion steps into (``k >= 1``) of :attr:`live`."""
        ok = self.live
        ok[:, 0] = False
        return ok


@dataclass(frozen=True)
class RunGeometry:
    """Per-sample slacks ``(E, K1, M)`` of the points the recursion and ``z0`` use (``u*_{k-1}``: NaN at ``k = 0``)."""

    seg: np.ndarray  # along [r_k, x_hat_k], each point's own F (lower bound)
    u_prev: np.ndarray  # h(u_{k-1}) in F(r_k)
    u_star: np.ndarray  # h(u*_k) in F(r_k)
    u_star_prev: np.ndarray  # h(u*_{k-1}) in F(r_k)
    self_r: np.ndarray  # r_k in F(r_k)
    self_hat: np.ndarray  # x_hat_k in F(x_hat_k)
    cell_change: np.ndarray  # (E, K1, M) bool: an enclosure's nearest wall differs at r_k and x_hat_k
    enclosure: np.ndarray  # (M,) bool
    rho0: np.ndarray  # (M,)

    @property
    def step_min(self) -> np.ndarray:
        """``(E, K1, M)`` the smallest slack of the step's and state term's points (``l_x``'s region)."""
        return np.fmin(np.fmin(self.seg, self.u_prev), self.u_star)


def _slack(loop: ControlLoop, at: np.ndarray, points: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Slack ``b_i - a_i^T p`` of ``points (N, 2)`` in ``F`` built at ``at (N, 2)`` at times ``t (N,)``."""
    geo = loop.scene.obstacle_geometry(at, t)
    a, b = geo.halfplanes(loop.margin)
    return b - np.einsum("nmj,nj->nm", a, points), a


def run_geometry(loop: ControlLoop, run: RunArrays) -> RunGeometry:
    """Every slack the recursion's constants depend on, at every sample of every episode."""
    E, K1, _ = run.r.shape
    M = loop.scene.n_obstacles
    H, c = loop.plant.output_map(0.0)
    t = np.broadcast_to(run.t[None], (E, K1)).reshape(-1)
    r = run.r.reshape(-1, 2)
    x_hat = np.nan_to_num(run.x_hat.reshape(-1, 2))
    u_prev = np.concatenate([np.broadcast_to(loop.u0, (E, 1, loop.u0.size)), run.u[:, :-1]], axis=1)
    u_star_prev = np.concatenate([np.full_like(run.u_star[:, :1], np.nan), run.u_star[:, :-1]], axis=1)
    pos = {name: (np.nan_to_num(v.reshape(-1, v.shape[-1])) @ H.T + c) for name, v in
           (("u_prev", u_prev), ("u_star", run.u_star), ("u_star_prev", u_star_prev))}
    s_r, a_r = _slack(loop, r, r, t)
    s_h, a_h = _slack(loop, x_hat, x_hat, t)
    out = {name: _slack(loop, r, p, t)[0] for name, p in pos.items()}
    e = np.linalg.norm(x_hat - r, axis=1)[:, None]
    seg = np.minimum(np.minimum(s_r, s_h), (s_r + s_h - e) / 2)
    enclosure = obstacle_kinds(loop.scene)
    change = (np.linalg.norm(a_r - a_h, axis=-1) > 1e-9) & enclosure[None]

    def shape(a: np.ndarray, bad: np.ndarray | None = None) -> np.ndarray:
        a = a.reshape(E, K1, M).copy()
        if bad is not None:
            a[bad] = np.nan
        return a

    no_prev = ~np.all(np.isfinite(u_star_prev), axis=-1)
    return RunGeometry(seg=shape(seg), u_prev=shape(out["u_prev"]), u_star=shape(out["u_star"]),
                       u_star_prev=shape(out["u_star_prev"], no_prev), self_r=shape(s_r), self_hat=shape(s_h),
                       cell_change=shape(change), enclosure=enclosure, rho0=curvature_radii(loop.scene))


def step_modes(loop: ControlLoop, run: RunArrays, delta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(held, predicted, other)`` ``(E, K1)`` bool: how each ``u_k`` came about, recomputed from the log.

    A step is Algorithm 1's from ``x_hat_k`` (none of the three), a step from the prediction
    ``h(u_{k-1})`` moved into ``F`` shrunk by ``delta`` where outside (``predicted``:
    perception.max_held, :func:`~percopt_cli.control.loop.into_free_space`), a hold (``u_k = u_{k-1}``) or
    something else (``other``).
    """
    E, K1, m = run.u.shape
    held = np.zeros((E, K1), dtype=bool)
    pred = np.zeros((E, K1), dtype=bool)
    step_ok = np.zeros((E, K1), dtype=bool)
    u_prev = np.broadcast_to(loop.u0, (E, m)).copy()
    for k in range(K1):
        t = float(run.t[k])
        H, c = loop.plant.output_map(t)
        r_d = loop.schedule.target(run.waypoint[:, k])
        scale = 1e-9 * (1.0 + np.max(np.abs(run.u[:, k]), axis=1))

        args = (loop, u_prev, k, t, r_d, H, run.u[:, k], scale)
        ok = step_ok[:, k] = _matches(run.x_hat[:, k], *args)
        pred[:, k] = ~ok & _matches(into_free_space(loop, u_prev @ H.T + c, t, delta), *args)
        held[:, k] = ~ok & ~pred[:, k] & (np.max(np.abs(run.u[:, k] - u_prev), axis=1) <= scale)
        u_prev = run.u[:, k]
    return held, pred, ~(step_ok | held | pred)


def _matches(x_used: np.ndarray, loop: ControlLoop, u_prev: np.ndarray, k: int, t: float, r_d: np.ndarray,
             H: np.ndarray, u_k: np.ndarray, tol: np.ndarray) -> np.ndarray:
    """``(E,)`` whether ``u_k`` is Algorithm 1's step from ``u_prev`` with the estimate ``x_used`` (no fault)."""
    finite = np.all(np.isfinite(x_used), axis=1)
    x0 = np.where(finite[:, None], x_used, 0.0)
    _, a, b = loop.free_space(x0, t)
    u_new, fault = step(u_prev, x0, k, loop.cost, loop.uc, loop.eta, r_d=r_d, a=a, b=b, H=H)
    return finite & ~fault & (np.max(np.abs(u_new - u_k), axis=1) <= tol)


def longest_runs(mask: np.ndarray) -> np.ndarray:
    """``(E, K1)`` the length of the run of True ending at each sample."""
    out = np.zeros(mask.shape, dtype=np.int64)
    for k in range(mask.shape[1]):
        out[:, k] = np.where(mask[:, k], (out[:, k - 1] if k else 0) + 1, 0)
    return out


def skipped_steps(loop: ControlLoop, run: RunArrays) -> np.ndarray:
    """``(E, K1)`` bool: ``u_k`` is not Algorithm 1's projected-gradient step from ``u_{k-1}`` and ``x_hat_k``.

    The step is recomputed from the logged ``x_hat_k`` with ``F`` built there; a fault (the
    estimate outside ``F``) or a held step (low confidence) shows up here.
    """
    E, K1, m = run.u.shape
    bad = np.zeros((E, K1), dtype=bool)
    u_prev = np.broadcast_to(loop.u0, (E, m)).copy()
    for k in range(K1):
        x_hat = run.x_hat[:, k]
        finite = np.all(np.isfinite(x_hat), axis=1)
        _, a, b = loop.free_space(np.where(finite[:, None], x_hat, 0.0), float(run.t[k]))
        H, _ = loop.plant.output_map(float(run.t[k]))
        r_d = loop.schedule.target(run.waypoint[:, k])
        u_k, fault = step(u_prev, np.where(finite[:, None], x_hat, 0.0), k, loop.cost, loop.uc, loop.eta,
                          r_d=r_d, a=a, b=b, H=H)
        scale = 1.0 + np.max(np.abs(run.u[:, k]), axis=1)
        bad[:, k] = fault | ~finite | (np.max(np.abs(u_k - run.u[:, k]), axis=1) > 1e-9 * scale)
        u_prev = run.u[:, k]
    return bad | run.fault


@dataclass(frozen=True)
class Violation:
    """One violated assumption: what was assumed, what the run did, where (first episode and sample), how often."""

    assumption: str
    assumed: str
    observed: str
    episode: int
    k: int
    count: int

    def line(self) -> str:
        more = f" (and at {self.count - 1} more samples)" if self.count > 1 else ""
        return (f"assumed {self.assumed} ({self.assumption}); the run had {self.observed} at episode "
                f"{self.episode}, sample {self.k}{more}")

    def to_dict(self) -> dict:
        return {"assumption": self.assumption, "assumed": self.assumed, "observed": self.observed,
                "episode": self.episode, "k": self.k, "count": self.count, "line": self.line()}


def _worst(values: np.ndarray, mask: np.ndarray, largest: bool) -> tuple[float, int, int]:
    """The worst value where ``mask``, and its (episode, sample)."""
    v = np.where(mask, values, -np.inf if largest else np.inf)
    flat = int(np.argmax(v) if largest else np.argmin(v))
    e, k = divmod(flat, values.shape[1])
    return float(values[e, k]), e, k


def _check(out: list, name: str, assumed: str, values: np.ndarray, bad: np.ndarray, largest: bool,
           fmt: str = "{:.4g} m") -> None:
    if bad.any():
        worst, e, k = _worst(values, bad, largest)
        out.append(Violation(name, assumed, fmt.format(worst), e, k, int(bad.sum())))


@dataclass(frozen=True)
class Region:
    """What a derivation assumed about the run: the slack ``delta``, the perception bound, the drift and ``|z_0|``.

    ``drift`` and ``z0`` are None when they were measured in the same log (nothing to check);
    ``drift_points`` says whether the drift's derivation needs ``h(u*_{k-1})`` in ``F(r_k)``.
    """

    delta: float | None
    eps: float
    drift: float | None
    z0: float | None
    drift_points: bool
    box: tuple[np.ndarray, np.ndarray] | None
    no_delta: str = ""  # why no slack is assumed (delta None)
    max_held: int | None = None  # perception.max_held: holds allowed, at most this many in a row
    body: float | None = None  # the vehicle's corner radius (render.vehicle_size / sqrt 2): the body's clearance

    def lines(self) -> list[str]:
        """The region in words, one line per assumption."""
        out = [f"every slack the recursion uses >= delta = {self.delta:g} m (true position, estimate and the segment "
               "between them in their own F_k; h(u_k-1) and h(u*_k) in F(r_k))" if self.delta is not None else
               f"no slack assumed ({self.no_delta or 'the constants were given by hand'})",
               "headings: all (the unicycle's c_w is the worst heading's contraction)",
               ("a projected-gradient step from x_hat_k at every sample k >= 1" if self.max_held is None else
                f"a projected-gradient step from x_hat_k, or from the prediction h(u_k-1) after {self.max_held} "
                f"holds, at every sample; at most {self.max_held} holds in a row")
               + "; the optimum u*_k found; no episode ends",
               f"|x_hat_k - r_k| <= eps = {self.eps:.4g} m at every accepted sample"]
        if self.body is not None:
            out.append(f"the vehicle's body (corners, {self.body:.4g} m from its centre) clear of every obstacle at "
                       "every sample and on the dense path between samples")
        if self.box is not None:
            out.append(f"inputs in U_c = [{_vec(self.box[0])}, {_vec(self.box[1])}]")
        if self.drift is not None:
            out.append(f"|u*_k - u*_k-1| <= drift = {self.drift:.4g} (derived)"
                       + (", h(u*_k-1) in F(r_k) with slack >= delta" if self.drift_points else ""))
        if self.z0 is not None:
            out.append(f"|z_0| <= z0 = {self.z0:.4g} (derived)")
        return out


def _vec(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.4g}" for x in np.atleast_1d(v)) + ")"


def violations(run: RunArrays, geom: RunGeometry, region: Region, skipped: np.ndarray,
               held: np.ndarray | None = None, predicted: np.ndarray | None = None) -> list[Violation]:
    """Every assumption of ``region`` the run broke, one :class:`Violation` each (empty: the region contains the run).

    ``skipped``: samples whose ``u_k`` is no step the region allows; ``held``: the holds (with
    ``region.max_held``: allowed, at most that many in a row; the perception bound is checked
    on the accepted samples only).
    """
    out: list[Violation] = []
    valid = run.valid
    ended = ~run.alive[:, 1:].all(axis=1) if run.alive.shape[1] > 1 else np.zeros(run.alive.shape[0], bool)
    if ended.any():
        e = int(np.flatnonzero(ended)[0])
        k = int(np.flatnonzero(~run.alive[e])[0])
        out.append(Violation("the run", "every episode runs to the end", "an episode that ended early", e, k,
                             int(ended.sum())))
    d = region.delta if region.delta is not None else -np.inf
    mn = np.min
    for name, arr, what in () if region.delta is None else (
            ("slack along [r_k, x_hat_k]", geom.seg, "slack of the true position, the estimate and the segment between them"),
            ("slack of h(u_k-1) in F(r_k)", geom.u_prev, "slack of the previous input's steady position h(u_k-1) in F(r_k)"),
            ("slack of h(u*_k) in F(r_k)", geom.u_star, "slack of the optimum's position h(u*_k) in F(r_k)")):
        s = mn(np.nan_to_num(arr, nan=np.inf), axis=-1) if arr.shape[-1] else np.full(valid.shape, np.inf)
        _check(out, name, f"{what} >= delta = {d:g} m", s, run.live & (s < d), largest=False)
    if region.drift is not None and region.drift_points and geom.u_star_prev.shape[-1]:
        s = mn(np.nan_to_num(geom.u_star_prev, nan=np.inf), axis=-1)
        _check(out, "slack of h(u*_k-1) in F(r_k)", f"slack of h(u*_k-1) in F(r_k) >= delta = {d:g} m (the derived "
               "drift compares problems k-1 and k there)", s, valid & (s < d), largest=False)
    _check(out, "gradient step", "a projected-gradient step from x_hat_k at every sample (Algorithm 1)" if
           region.max_held is None else "a gradient step from x_hat_k or the prediction h(u_k-1), or a hold",
           skipped.astype(float), valid & skipped, largest=True, fmt="a skipped or held step ({:.0f})")
    accepted = valid & ~skipped
    if region.max_held is not None and held is not None:
        runs = longest_runs(held & run.live).astype(float)
        _check(out, "holds in a row", f"at most perception.max_held = {region.max_held} holds in a row", runs,
               run.live & (runs > region.max_held), largest=True, fmt="{:.0f} holds in a row")
        accepted = accepted & ~held & (~predicted if predicted is not None else True)
    no_opt = valid & ~run.optimum_ok
    _check(out, "optimum", "the optimum u*_k of every sample's problem", no_opt.astype(float), no_opt, largest=True,
           fmt="no optimum found ({:.0f})")
    e = run.e
    _check(out, "perception bound", f"|x_hat_k - r_k| <= eps = {region.eps:.4g} m", e,
           accepted & (e > region.eps * (1 + 1e-9)), largest=True)
    if region.drift is not None:
        dr = np.zeros_like(run.z_norm)
        dr[:, 1:] = np.linalg.norm(np.diff(run.u_star, axis=1), axis=-1)
        _check(out, "drift", f"|u*_k - u*_k-1| <= drift = {region.drift:.4g}", dr,
               valid & (dr > region.drift * (1 + 1e-9)), largest=True, fmt="{:.4g}")
    if region.z0 is not None:
        z0 = np.zeros_like(run.z_norm)
        z0[:, 0] = run.z_norm[:, 0]
        first = np.zeros_like(valid)
        first[:, 0] = True
        _check(out, "z0", f"|z_0| <= z0 = {region.z0:.4g}", z0, first & (z0 > region.z0 * (1 + 1e-9)), largest=True,
               fmt="{:.4g}")
    if region.box is not None:
        lo, hi = region.box
        outside = valid & np.any((run.u < lo - 1e-9) | (run.u > hi + 1e-9), axis=-1)
        _check(out, "input box", "u_k in U_c", outside.astype(float), outside, largest=True, fmt="an input outside ({:.0f})")
    return out


@dataclass(frozen=True)
class RunConstants:
    """The region-dependent constants over the region a run visited: per sample ``(E, K1)`` and their sup."""

    l_x: np.ndarray
    l_F: np.ndarray
    l_self: np.ndarray
    jump: np.ndarray
    min_slack: float
    where: tuple[int, int]

    def sup(self, valid: np.ndarray) -> dict[str, float]:
        def mx(a: np.ndarray) -> float:
            v = a[valid]
            return float(np.max(v)) if v.size else 0.0

        return {"l_x": mx(self.l_x), "l_F": mx(self.l_F), "l_self": mx(self.l_self), "jump": mx(self.jump)}


def run_constants(run: RunArrays, geom: RunGeometry, margin: float, barrier: bool) -> RunConstants:
    """``l_x``, ``l_F``, ``l_self`` and ``jump`` at every sample, from the slacks the run had (position units).

    ``l_x = 1 + lambda_k sum_i 1 / s_i^2`` with ``s_i`` the smallest slack of the step's points;
    ``l_F = sum_keep-out lambda_k / ((margin + rho0 + s) s)`` and ``l_self = 1 + lambda_k sum_i 1 / s_i^2``
    along ``[r_k, x_hat_k]``; ``jump = lambda_k (1 / s(x_hat) + 1 / s(r))`` where an enclosure's
    nearest wall changes between ``r_k`` and ``x_hat_k``. A slack ``<= 0`` gives ``inf``.
    """
    E, K1 = run.z_norm.shape
    lam = (run.lam if barrier else np.zeros_like(run.lam))[None, :, None]
    lam = np.nan_to_num(lam)

    def inv2(s: np.ndarray) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(s > 0, 1.0 / np.where(s > 0, s, 1.0) ** 2, np.inf)

    step = geom.step_min
    if step.shape[-1] == 0 or not barrier or not np.any(lam > 0):
        zero = np.zeros((E, K1))
        return RunConstants(l_x=zero + 1, l_F=zero, l_self=zero + 1, jump=zero, min_slack=np.inf, where=(0, 0))
    with np.errstate(invalid="ignore"):
        l_x = 1.0 + np.sum(lam * inv2(step), axis=-1)
        seg = geom.seg
        l_self = 1.0 + np.sum(lam * inv2(seg), axis=-1)
        keep = ~geom.enclosure
        with np.errstate(divide="ignore"):
            tf = np.where(seg > 0, lam / ((margin + geom.rho0 + np.maximum(seg, 0)) * np.where(seg > 0, seg, 1.0)),
                          np.inf)
        l_F = np.sum(np.where(keep, tf, 0.0), axis=-1)
        with np.errstate(divide="ignore"):
            jmp = lam * (1.0 / geom.self_r + 1.0 / geom.self_hat)
        jump = np.sum(np.where(geom.cell_change, jmp, 0.0), axis=-1)
    s = np.nan_to_num(np.min(step, axis=-1), nan=np.inf)
    s = np.where(run.valid, s, np.inf)
    flat = int(np.argmin(s))
    return RunConstants(l_x=l_x, l_F=l_F, l_self=l_self, jump=jump, min_slack=float(s.ravel()[flat]),
                        where=divmod(flat, K1))

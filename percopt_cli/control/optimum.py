"""The optimum ``(u*_k, x*_k)`` of the time-varying problem, solved at every sample.

    u*_k = argmin_{u in U_c}  phi_k(u) + psi_k(h_r(u, w_k)),   x*_k = h(u*_k, w_k)

Both plants have an affine steady position ``h_r(u, w) = H u + c(w)`` and both ``phi_k``
and the tracking part of ``psi_k`` are quadratic, so the problem is

    min_u 1/2 u^T Q u + q^T u - lambda_k sum_{i in F} log(g_i - G_i u)   s.t.  G u < g

with the rows of ``G u < g`` the free-space half-planes mapped to ``u`` (``G_i = a_i^T H``,
``g_i = b_i - a_i^T c``) and the half-spaces of ``U_c``. It is strictly convex when
``H`` has full column rank or ``phi`` is a quadratic with positive weight.

Solver (:func:`solve_barrier`): a vectorized primal log-barrier path-following method.
For a path parameter ``mu`` each row carries the barrier weight ``w_i + mu`` (``w_i =
lambda_k`` on free-space rows, 0 on ``U_c`` rows); ``mu`` is driven from about the
starting point's slack down to ``mu_final`` (1e-12). The scaled barrier function is
self-concordant (every weight ``(w_i + mu)/mu >= 1``), so damped Newton steps
``1/(1 + delta)`` (``delta`` the Newton decrement) stay strictly feasible and converge
from any interior start; each episode follows its own ``mu``. The result differs from
the exact minimiser by ``O(mu_final)``: well below 1e-9 on the problems percopt builds.

Which free space: ``F_k`` for the optimum is built at the TRUE position ``r_k`` (the
problem the controller would face with perfect perception at that sample), for both
the perception loop and its perfect-state twin. ``h_r(u) = r_k`` is then strictly
inside ``F_k`` whenever the vehicle is clear of the inflated obstacles, which gives the
solver an interior start; otherwise a phase-I problem finds one (or reports the
sample infeasible, ``u* = nan``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from percopt_cli.control.costs import Cost

__all__ = ["BarrierResult", "solve_barrier", "phase_one", "OptimumProblem", "solve_optimum"]

MU_FINAL = 1e-12


@dataclass(frozen=True)
class BarrierResult:
    """Solution of :func:`solve_barrier` for a batch: ``z (N, d)``, per-episode ``mu``, iterations, success."""

    z: np.ndarray
    mu: np.ndarray
    iterations: int
    converged: np.ndarray


def _slack(G: np.ndarray, g: np.ndarray, z: np.ndarray) -> np.ndarray:
    return g - np.einsum("nmd,nd->nm", G, z)


def _solve_small(Hm: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Batched ``Hm x = rhs`` for ``(N, d, d)``; closed form for ``d = 2`` (the common case)."""
    if Hm.shape[1] == 2:
        a, b, c, d = Hm[:, 0, 0], Hm[:, 0, 1], Hm[:, 1, 0], Hm[:, 1, 1]
        det = a * d - b * c
        return np.stack([(d * rhs[:, 0] - b * rhs[:, 1]) / det, (a * rhs[:, 1] - c * rhs[:, 0]) / det], axis=1)
    return np.linalg.solve(Hm, rhs[..., None])[..., 0]


def _merit(Qa, qa, Ga, ga, c, z):
    """``f_mu(z) = 1/2 z^T Q z + q^T z - sum_i c_i log s_i`` (``+inf`` outside)."""
    s = ga - (Ga @ z[..., None])[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        logs = np.log(np.where(s > 0, s, 1.0))
    val = 0.5 * np.einsum("nd,nd->n", z, (Qa @ z[..., None])[..., 0]) + np.einsum("nd,nd->n", qa, z)
    val = val - np.einsum("nm,nm->n", c, logs)
    return np.where(np.all(s > 0, axis=1), val, np.inf)


def _step_length(Qa, qa, Ga, ga, c, za, s, dz, lam2) -> np.ndarray:
    """Fraction to the boundary (1% of every slack kept), then Armijo backtracking on ``f_mu``."""
    gdz = (Ga @ dz[..., None])[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(gdz > 0, s / gdz, np.inf)
    t = np.minimum(1.0, 0.99 * ratio.min(axis=1))
    f0 = _merit(Qa, qa, Ga, ga, c, za)
    for _ in range(40):
        f1 = _merit(Qa, qa, Ga, ga, c, za + t[:, None] * dz)
        # Near the solution the decrease is below round-off: the full step is taken.
        bad = ~(f1 <= f0 - 0.25 * t * lam2 + 1e-14 * np.abs(f0)) & (lam2 > 1e-14)
        if not bad.any():
            break
        t = np.where(bad, 0.5 * t, t)
    return t


def solve_barrier(Q: np.ndarray, q: np.ndarray, G: np.ndarray, g: np.ndarray, w: np.ndarray, z0: np.ndarray,
                  *, mu0: np.ndarray | float | None = None, mu_final: float = MU_FINAL, shrink: float = 1e-4,
                  max_iter: int = 100) -> BarrierResult:
    """Minimise ``1/2 z^T Q z + q^T z - sum_i w_i log(g_i - G_i z)`` over ``G z < g``, batched.

    Parameters
    ----------
    Q : (N, d, d) positive semidefinite (with the barrier, positive definite on the set).
    q : (N, d).
    G, g : (N, M, d), (N, M) constraint rows; ``z0`` must satisfy ``G z0 < g`` strictly.
    w : (N, M) nonnegative barrier weights of the objective itself.
    z0 : (N, d) strictly feasible start.
    mu0 : starting path parameter per episode (default: the smallest slack at ``z0``,
        clipped to ``[mu_final, 1e-2]``).
    mu_final : the last path parameter.
    shrink : factor applied to ``mu`` once an episode is centred (``delta <= 1/2``).

    Returns
    -------
    BarrierResult
        ``z`` the minimiser of the ``mu_final`` barrier problem; ``converged`` where the
        squared Newton decrement fell below 1e-20 at ``mu_final`` (so, by Newton's
        quadratic convergence, the remaining error is far below 1e-10) within ``max_iter`` steps.

    Notes
    -----
    Per step: ``grad = Q z + q + sum_i (w_i + mu) G_i / s_i``,
    ``hess = Q + sum_i (w_i + mu) G_i G_i^T / s_i^2``, Newton direction ``dz``, squared
    decrement ``lambda^2 = -grad^T dz``; the step is the largest of ``1, 1/2, 1/4, ...``
    that keeps 1% of every slack (fraction to the boundary) and decreases ``f_mu`` by
    Armijo's rule (waived once ``lambda^2 < 1e-14``, where the decrease is round-off). ``mu`` shrinks once ``lambda^2 <= mu / 4`` (the episode is centred:
    the decrement ``delta = lambda / sqrt(mu)`` of the self-concordant ``f_mu / mu`` is
    at most 1/2). Finished episodes drop out of the batch.
    """
    z = np.array(z0, dtype=np.float64, copy=True)
    n, d = z.shape
    if mu0 is None:
        s0 = _slack(G, g, z)
        mu = np.clip(s0.min(axis=1) if s0.shape[1] else np.full(n, mu_final), mu_final, 1e-2)
    else:
        mu = np.broadcast_to(np.asarray(mu0, dtype=np.float64), (n,)).copy()
    done = np.zeros(n, dtype=bool)
    idx = np.arange(n)  # episodes still iterating
    Qa, qa, Ga, ga, wa, za, mua = Q, q, G, g, w, z.copy(), mu.copy()
    GT = np.swapaxes(Ga, 1, 2)
    it = 0
    for _ in range(max_iter):
        it += 1
        s = ga - (Ga @ za[..., None])[..., 0]
        c = wa + mua[:, None]
        inv = c / s
        grad = (Qa @ za[..., None])[..., 0] + qa + (GT @ inv[..., None])[..., 0]
        hess = Qa + GT @ (Ga * (inv / s)[..., None])
        dz = -_solve_small(hess, grad)
        lam2 = np.maximum(-np.einsum("nd,nd->n", grad, dz), 0.0)
        za = za + _step_length(Qa, qa, Ga, ga, c, za, s, dz, lam2)[:, None] * dz
        finished = (mua <= mu_final) & (lam2 < 1e-20)
        mua = np.where(lam2 <= 0.25 * mua, np.maximum(mua * shrink, mu_final), mua)
        if finished.any():
            z[idx[finished]] = za[finished]
            mu[idx[finished]] = mua[finished]
            done[idx[finished]] = True
            keep = ~finished
            if not keep.any():
                break
            idx = idx[keep]
            Qa, qa, Ga, ga, wa, za, mua = Qa[keep], qa[keep], Ga[keep], ga[keep], wa[keep], za[keep], mua[keep]
            GT = np.swapaxes(Ga, 1, 2)
    if idx.size and not done[idx].all():
        z[idx] = za
        mu[idx] = mua
    return BarrierResult(z=z, mu=mu, iterations=it, converged=done)


def phase_one(G: np.ndarray, g: np.ndarray, z0: np.ndarray, max_iter: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """A strictly feasible point of ``G z < g`` per episode, or report there is none.

    Solves ``min_{z, t} t`` s.t. ``G z - t < g`` (so ``-t`` is the largest uniform slack)
    with :func:`solve_barrier` from ``(z0, max(G z0 - g) + 1)``. Returns ``(z (N, d),
    feasible (N,))``; ``feasible`` where the optimal ``t < 0``.
    """
    n, m, d = G.shape
    Gt = np.concatenate([G, -np.ones((n, m, 1))], axis=2)
    t0 = np.max(np.einsum("nmd,nd->nm", G, z0) - g, axis=1) + 1.0
    zt0 = np.concatenate([z0, t0[:, None]], axis=1)
    Q = np.zeros((n, d + 1, d + 1))
    q = np.zeros((n, d + 1))
    q[:, -1] = 1.0
    # The extra row t > -10 keeps the problem bounded below when the set is unbounded
    # (any t < 0 already certifies a strictly feasible z).
    Gt = np.concatenate([Gt, np.tile(np.r_[np.zeros(d), -1.0], (n, 1, 1))], axis=1)
    gt = np.concatenate([g, np.full((n, 1), 10.0)], axis=1)
    res = solve_barrier(Q, q, Gt, gt, np.zeros((n, m + 1)), zt0, mu0=1.0, mu_final=1e-6, shrink=0.1,
                        max_iter=max_iter)
    z = res.z[:, :d]
    feasible = np.all(_slack(G, g, z) > 0, axis=1)
    return z, feasible


@dataclass(frozen=True)
class OptimumProblem:
    """The problem at one sample for a batch: everything :func:`solve_optimum` needs."""

    Q: np.ndarray  # (N, m, m)
    q: np.ndarray  # (N, m)
    G: np.ndarray  # (N, M, m): free-space rows first, then U_c rows
    g: np.ndarray  # (N, M)
    w: np.ndarray  # (N, M)


def build_problem(cost: Cost, k: int, r_d: np.ndarray, a: np.ndarray, b: np.ndarray, H: np.ndarray,
                  c: np.ndarray, Uc_G: np.ndarray, Uc_g: np.ndarray) -> OptimumProblem:
    """Assemble ``phi_k(u) + psi_k(H u + c)`` with ``F_k = {r : a_i^T r < b_i}`` and ``U_c = {G u <= g}``.

    ``1/2 |H u + c - r_d|^2`` gives ``Q = H^T H``, ``q = H^T (c - r_d)``; ``phi`` adds its own
    quadratic; the free-space rows are ``G_i = a_i^T H``, ``g_i = b_i - a_i^T c``.
    """
    n = r_d.shape[0]
    m = H.shape[1]
    Qphi, qphi = cost.phi.quadratic()
    Q = np.broadcast_to(H.T @ H + Qphi, (n, m, m)).copy()
    q = (c[None] - r_d) @ H + qphi
    rows_G = [np.broadcast_to(Uc_G, (n,) + Uc_G.shape)]
    rows_g = [np.broadcast_to(Uc_g, (n,) + Uc_g.shape)]
    rows_w = [np.zeros((n, Uc_g.shape[0]))]
    if cost.psi.barrier and a.shape[1]:
        rows_G.insert(0, np.einsum("nmj,jk->nmk", a, H))
        rows_g.insert(0, b - np.einsum("nmj,j->nm", a, c))
        rows_w.insert(0, np.full(b.shape, float(cost.lam(k))))
    return OptimumProblem(Q=Q, q=q, G=np.concatenate(rows_G, axis=1), g=np.concatenate(rows_g, axis=1),
                          w=np.concatenate(rows_w, axis=1))


def solve_optimum(problem: OptimumProblem, starts: list[np.ndarray], warm: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``u*`` for a batch from the first strictly feasible of ``starts`` (each ``(N, m)``), else phase I.

    The candidates are tried in order; an episode with none strictly feasible gets a
    phase-I point. With ``warm``, ``starts[0]`` is the previous sample's solution: the
    episodes starting there begin at ``mu = mu_final`` (it was centred there), the others
    at their smallest slack. Returns ``(u_star (N, m), ok (N,))``; where the problem is infeasible
    or the solver did not converge, ``u_star`` is nan and ``ok`` False.
    """
    G, g = problem.G, problem.g
    n, m = problem.q.shape
    z0 = np.full((n, m), np.nan)
    have = np.zeros(n, dtype=bool)
    mu0 = None
    for i, cand in enumerate(starts):
        cand = np.asarray(cand, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            ok = ~have & np.all(np.isfinite(cand), axis=1) & np.all(_slack(G, g, np.nan_to_num(cand)) > 0, axis=1)
        z0[ok] = cand[ok]
        if warm and i == 0:
            from_warm = ok
        have |= ok
    feasible = have.copy()
    if not have.all():
        idx = np.flatnonzero(~have)
        seed = np.nan_to_num(np.asarray(starts[0], dtype=np.float64)[idx]) if starts else np.zeros((idx.size, m))
        z1, f1 = phase_one(G[idx], g[idx], seed)
        z0[idx] = z1
        feasible[idx] = f1
    u = np.full((n, m), np.nan)
    if warm and feasible.any():
        s0 = _slack(G, g, np.nan_to_num(z0))
        mu0 = np.where(from_warm, MU_FINAL, np.clip(s0.min(axis=1) if s0.shape[1] else MU_FINAL, MU_FINAL, 1e-2))
    if feasible.any():
        sel = np.flatnonzero(feasible)
        res = solve_barrier(problem.Q[sel], problem.q[sel], G[sel], g[sel], problem.w[sel], z0[sel],
                            mu0=mu0[sel] if mu0 is not None else None)
        u[sel] = res.z
        conv = np.zeros(n, dtype=bool)
        conv[sel] = res.converged
        feasible &= conv
        u[~feasible] = np.nan
    return u, feasible

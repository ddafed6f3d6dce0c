"""Theorem 1's recursion driven by a drive *sequence* instead of its supremum (docs/theory.md).

The proof gives, elementwise and for every ``k >= 0``,

    omega_{k+1} <= M1_{k+1} omega_k + M2_{k+1} nu_{k+1} + M3_{k+1} sqrt(sigma_w) + M4 j_{k+1},
    nu_k = (|u*_k - u*_{k-1}|, |x_hat_k - r_k|),

with nonnegative matrices, so iterating it with any upper bounds on the drive gives an upper
bound on ``omega_k`` and ``|z_k| <= |P omega_k|``. Two uses:

* :func:`scheduled_bound` (a priori): constant matrices, the drift of a time schedule known in
  advance (a waypoint jump only where the schedule switches, the barrier's motion between), the
  perception bound ``eps`` at every sample;
* :func:`switched_omega` (a priori): the same with every hold pattern ``perception.max_held``
  allows (steps, holds, predicted steps), the bound the a priori tube (:mod:`.tube`) is built from;
* :func:`a_posteriori_bound`: per episode, the drift and perception error measured in a log and
  the constants of the region each sample visited -- a check of the recursion on that run, not
  a guarantee for other runs.
"""

from __future__ import annotations

import math

import numpy as np

from percopt_cli.control.bounds.theorem import BoundInputs, _norm2x2, corrected_matrices, output_matrices

__all__ = ["scheduled_bound", "a_posteriori_bound", "forced_response", "held_matrices", "predicted_matrices",
           "switched_omega", "omega0_box"]


def forced_response(M1: np.ndarray, drive: np.ndarray) -> np.ndarray:
    """``f_0 = 0``, ``f_k = M1_k f_{k-1} + drive_k``: ``(..., K1, 2)`` for ``M1 (..., K1, 2, 2)`` or ``(2, 2)``."""
    f = np.zeros(drive.shape)
    const = M1.ndim == 2
    for k in range(1, drive.shape[-2]):
        A = M1 if const else M1[..., k, :, :]
        f[..., k, :] = np.einsum("...ij,...j->...i", A, f[..., k - 1, :]) + drive[..., k, :]
    return f


def _transient(M1: np.ndarray, P: np.ndarray, Q: np.ndarray, K1: int) -> np.ndarray:
    """``|P M1^k Q|`` for ``k = 0..K1-1`` (constant ``M1``)."""
    pw = np.empty((K1, 2, 2))
    pw[0] = np.eye(2)
    for k in range(1, K1):
        pw[k] = pw[k - 1] @ M1
    return _norm2x2(P @ pw @ Q)


def scheduled_bound(inp: BoundInputs, variant: str, drift_seq: np.ndarray) -> np.ndarray:
    """``|P M1^k Q| |z_0| + |P f_k|`` with the a priori drift sequence ``drift_seq (K1,)`` (``drift_seq[0]`` unused).

    ``f`` is the forced response to ``M2 (drift_k, eps) + M3 sqrt(sigma_w) + M4 jump``; the
    matrices are the variant's (``l_e`` of ``corrected`` or ``tight``).
    """
    M1, M2, M3, M4 = corrected_matrices(inp, inp.l_x, inp.l_e(variant))
    K1 = drift_seq.shape[0]
    nu = np.stack([np.asarray(drift_seq, dtype=np.float64), np.full(K1, inp.eps)], axis=-1)
    drive = nu @ M2.T + M3 * math.sqrt(inp.sigma_w) + M4 * inp.jump
    P, Q = output_matrices(inp)
    f = forced_response(M1, drive)
    return _transient(M1, P, Q, K1) * inp.z0 + np.linalg.norm(f @ P.T, axis=-1)


def held_matrices(inp: BoundInputs, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``M1, M2, M3`` of a sample whose step was skipped or held (``u_k = u_{k-1}``).

    ``|u_k - u*_k| <= |u_{k-1} - u*_{k-1}| + |u*_k - u*_{k-1}|`` and, with no jump of ``u``,
    ``W_k <= e W_{k-1} + sqrt(tau sigma_w)``; the estimate is not used.
    """
    M1 = np.zeros(shape + (2, 2))
    M1[..., 0, 0] = 1.0
    M1[..., 1, 1] = inp.e
    M2 = np.zeros(shape + (2, 2))
    M2[..., 0, 0] = 1.0
    M3 = np.zeros(shape + (2,))
    M3[..., 1] = math.sqrt(inp.tau)
    return M1, M2, M3


def predicted_matrices(inp: BoundInputs, l_x, l_e, sharp: bool = False
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``M1, M2, M3, M4`` of a *predicted* step: the gradient step with ``x_hat_k = h(u_{k-1})`` (perception.max_held).

    The step's gradient error is ``|G(h(u_{k-1})) - grad psi(h(u_{k-1}); F(x_k))| <= (l_x + l_e)
    |x_k - h(u_{k-1})| + jump`` (through ``G(x_k)``): the state term's coefficient is ``l_x + l_e``
    and no perception error enters (M2's second column unused: drive it with ``eps = 0``).
    ``c_P`` is the exact step's (it keeps ``l_x``).
    """
    M1, M2, M3, M4 = corrected_matrices(inp, l_x, l_e, sharp)
    l_s = np.asarray(l_x, dtype=np.float64) + np.asarray(l_e, dtype=np.float64)
    X = inp.eta * l_s * inp.l_hu ** 2
    M1[..., 0, 1] = inp.eta * l_s * inp.l_hu * inp.e / math.sqrt(inp.d1)
    M1[..., 1, 1] = inp.c_w * (1 + X)
    M3[..., 0] = inp.eta * l_s * inp.l_hu * math.sqrt(inp.tau) / math.sqrt(inp.d1)
    M3[..., 1] = math.sqrt(inp.d2 / inp.d1) * (1 + X) * math.sqrt(inp.tau)
    return M1, M2, M3, M4


def omega0_box(inp: BoundInputs) -> np.ndarray:
    """``(2,)`` elementwise bound on ``omega_0 <= Q (|x_0 - x*_0|, |u_0 - u*_0|)`` over ``|z_0| <= z0``."""
    return inp.z0 * np.array([1.0, math.sqrt(inp.d2 * (1.0 + inp.l_hu ** 2))])


def switched_omega(inp: BoundInputs, variant: str, drift_seq: np.ndarray, max_held: int | None,
                   omega0: np.ndarray | None = None, sharp: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """A priori ``omega_k`` bound ``(K1, 2)`` and ``|z_k|`` bound ``(K1,)`` over every admissible hold pattern.

    ``max_held = None``: a gradient step from an accepted estimate (``|e| <= eps``) at every
    sample. ``max_held = H``: at each sample the step is accepted, or held (``u_k = u_{k-1}``,
    :func:`held_matrices`) at most ``H`` times in a row, and after ``H`` holds it is accepted
    or *predicted* (:func:`predicted_matrices`). The bound tracks one vector per number ``j`` of
    holds in a row; each mode's map ``omega -> A omega + d`` is monotone (``A, d >= 0``), so the
    elementwise maximum over the modes that reach ``j`` bounds every pattern (docs/theory.md).
    ``omega0``: an elementwise bound on ``omega_0`` (default :func:`omega0_box`); ``sharp``: the
    gradient step's contraction ``max(|1 - eta mu|, |1 - eta l|)`` (:func:`~.theorem.corrected_matrices`).
    """
    l_x, l_e = inp.l_x, inp.l_e(variant)
    S1, S2, S3, S4 = corrected_matrices(inp, l_x, l_e, sharp)
    P1, P2, P3, P4 = predicted_matrices(inp, l_x, l_e, sharp)
    H1, H2, H3 = held_matrices(inp, ())
    K1 = drift_seq.shape[0]
    sw = math.sqrt(inp.sigma_w)
    n = 1 if max_held is None else max_held + 1
    om = np.zeros((n, 2))
    reach = np.zeros(n, dtype=bool)
    om[0] = omega0_box(inp) if omega0 is None else omega0
    reach[0] = True
    if n > 1:  # sample 0 itself may be held (u_0 = u_-1): z0 covers it (derive.z0_constant)
        om[1], reach[1] = om[0], True
    out = np.empty((K1, 2))
    P, _ = output_matrices(inp)
    bound = np.empty(K1)

    def record(k: int) -> None:
        live = om[reach]
        out[k] = live.max(axis=0)
        bound[k] = float(np.max(np.linalg.norm(live @ P.T, axis=-1)))

    record(0)
    for k in range(1, K1):
        d = float(drift_seq[k])
        dS = S2 @ np.array([d, inp.eps]) + S3 * sw + S4 * inp.jump
        new = np.zeros_like(om)
        new_reach = np.zeros_like(reach)
        new[0] = np.max(om[reach] @ S1.T, axis=0) + dS
        new_reach[0] = True
        if max_held is not None:
            if reach[-1]:
                dP = P2 @ np.array([d, 0.0]) + P3 * sw + P4 * inp.jump
                new[0] = np.maximum(new[0], P1 @ om[-1] + dP)
            dH = H2 @ np.array([d, 0.0]) + H3 * sw
            for j in range(1, n):
                if reach[j - 1]:
                    new[j], new_reach[j] = H1 @ om[j - 1] + dH, True
        om, reach = new, new_reach
        record(k)
    return out, bound


def a_posteriori_bound(inp: BoundInputs, variant: str, *, l_x: np.ndarray, l_e: np.ndarray, jump: np.ndarray,
                       drift: np.ndarray, e: np.ndarray, x_err0: np.ndarray, u_err0: np.ndarray,
                       held: np.ndarray | None = None) -> np.ndarray:
    """Per episode ``(E, K1)``: the recursion with each sample's constants and measured drive.

    Parameters
    ----------
    inp : the plant's constants (``d1, d2, c_w, mu, l_u, l_hu, tau, eta, sigma_w``).
    variant : ``corrected`` or ``tight`` (only names the source of ``l_e``).
    l_x, l_e, jump : ``(E, K1)`` the constants of the region sample ``k`` visited.
    drift, e : ``(E, K1)`` ``|u*_k - u*_{k-1}|`` and ``|x_hat_k - r_k|`` (entry 0 unused).
    x_err0, u_err0 : ``(E,)`` ``|x_0 - x*_0|`` and ``|u_0 - u*_0|``: ``omega_0 <= Q (x_err0, u_err0)``.
    held : ``(E, K1)`` samples whose step was skipped or held: :func:`held_matrices` there.

    Non-finite constants (a sample outside the barrier's domain) give an infinite bound from
    that sample on.
    """
    del variant
    M1, M2, M3, M4 = corrected_matrices(inp, l_x, l_e)
    jump = np.where(np.isfinite(jump), jump, np.inf)
    if held is not None and held.any():
        H1, H2, H3 = held_matrices(inp, held.shape)
        sel = held[..., None, None]
        M1, M2 = np.where(sel, H1, M1), np.where(sel, H2, M2)
        M3 = np.where(held[..., None], H3, M3)
        M4 = np.where(held[..., None], 0.0, M4)
        jump = np.where(held, 0.0, jump)
    nu = np.stack([drift, e], axis=-1)
    with np.errstate(invalid="ignore"):
        drive = (np.einsum("ekij,ekj->eki", M2, nu) + M3 * math.sqrt(inp.sigma_w) + M4 * jump[..., None])
    P, Q = output_matrices(inp)
    omega = np.zeros(drive.shape)
    omega[:, 0] = np.stack([x_err0, u_err0], axis=-1) @ Q.T
    with np.errstate(invalid="ignore", over="ignore"):
        for k in range(1, drive.shape[1]):
            omega[:, k] = np.einsum("eij,ej->ei", M1[:, k], omega[:, k - 1]) + drive[:, k]
        out = np.linalg.norm(omega @ P.T, axis=-1)
    return np.where(np.isfinite(out), out, np.inf)

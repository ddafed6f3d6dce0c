"""Theorem 1's recursion driven by a drive *sequence* instead of its supremum (docs/theory.md).

The proof gives, elementwise and for every ``k >= 0``,

    omega_{k+1} <= M1_{k+1} omega_k + M2_{k+1} nu_{k+1} + M3_{k+1} sqrt(sigma_w) + M4 j_{k+1},
    nu_k = (|u*_k - u*_{k-1}|, |x_hat_k - r_k|),

with nonnegative matrices, so iterating it with any upper bounds on the drive gives an upper
bound on ``omega_k`` and ``|z_k| <= |P omega_k|``. Two uses:

* :func:`scheduled_bound` (a priori): constant matrices, the drift of a time schedule known in
  advance (a waypoint jump only where the schedule switches, the barrier's motion between), the
  perception bound ``eps`` at every sample;
* :func:`a_posteriori_bound`: per episode, the drift and perception error measured in a log and
  the constants of the region each sample visited -- a check of the recursion on that run, not
  a guarantee for other runs.
"""

from __future__ import annotations

import math

import numpy as np

from percopt_cli.control.bounds.theorem import BoundInputs, _norm2x2, corrected_matrices, output_matrices

__all__ = ["scheduled_bound", "a_posteriori_bound", "forced_response"]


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

"""Theorem 1 of Cothren et al. (IFAC 2023): conditions, ``r_M1, c_M1`` and the bound, from given constants.

Three variants (:data:`VARIANTS`), all computed from one set of constants
(:class:`BoundInputs`):

* ``printed``   -- the theorem exactly as the paper prints it (``l_hx`` read as ``l_hu``);
* ``corrected`` -- what the appendix's argument supports with causal timing (``u_k`` held
  on ``[k tau, (k+1) tau)``); the default for guarantees;
* ``tight``     -- the corrected recursion summed exactly (``|P M1^k Q|`` and
  ``(I - M1)^-1`` instead of ``r c^k`` and ``r / (1 - c)``).

Notation (docs/theory.md derives every line)::

    omega_k = (|u_k - u*_k|, W_k),  W_k = sqrt(V(x_k, u_k, w_k)),  e = exp(-d3 tau / 2)
    c_w = e sqrt(d2 / d1),  l = l_u + l_hu^2 l_x,  c_P = sqrt(1 - eta (2 mu - eta l^2)),
    X = eta l_x l_hu^2,  m1 = min(1, sqrt d1),  m2 = max(1, sqrt d2)

    corrected:  omega_{k+1} <= M1 omega_k + M2 (drift, eps) + M3 sqrt(sigma_w)
    M1 = [[c_P, eta l_x l_hu e / sqrt d1], [sqrt d2 l_hu (1 + c_P), c_w (1 + X)]]
    M2 = [[c_P, eta l_x l_hu], [sqrt d2 l_hu (1 + c_P), sqrt d2 X]]
    M3 = [[eta l_x l_hu sqrt(tau) / sqrt d1], [sqrt(d2 / d1) (1 + X) sqrt(tau)]]
    |z_k| <= N1 N2 r c^k |z_0| + N1 r / (1 - c) (|M2| |(drift, eps)| + |M3| sqrt(sigma_w))

Pure numpy/scipy; it never prints. The constants come from the config or from
:mod:`.derive`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from percopt_cli.control.bounds.contraction import unicycle_tau_for_J
from percopt_cli.core.errors import ConfigError
from percopt_cli.core.reprs import short_repr

CONSTANT_NAMES: tuple[str, ...] = (
    "d1", "d2", "d3", "mu", "l_u", "l_x", "l_hu", "sigma_w", "drift", "eps", "z0",
)
"""The constants of Theorem 1 a user gives in ``bounds.constants`` (tau, eta come from the loop)."""

PERCEPTION_NAMES: tuple[str, ...] = ("l_F", "l_self", "jump")
"""The free space's dependence on the estimate (docs/theory.md, "F_k is built at the estimate"):

* ``l_F``: Lipschitz constant of ``r_hat -> grad psi(r; F(r_hat))`` (the split of the corrected variant,
  whose error coefficient is ``l_x + l_F``);
* ``l_self``: Lipschitz constant of ``r -> grad psi(r; F(r))`` (the tight variant's coefficient,
  ``min(l_self, l_x + l_F)``);
* ``jump``: the largest jump of that gradient where ``F``'s map is discontinuous (an enclosure's
  nearest wall changes), an additive gradient error.

Without obstacles (or without the barrier) they are 0, ``l_x`` and 0."""

VARIANTS: tuple[str, ...] = ("printed", "corrected", "tight")

#: Largest power of M1 examined when computing r(c) (the certificate index K must be below it).
K_MAX = 1 << 14


# --------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class BoundInputs:
    """The constants of Theorem 1, the loop's ``tau`` and ``eta``, and where each came from.

    Attributes
    ----------
    d1, d2, d3 : Lyapunov constants: ``d1 |x - h|^2 <= V <= d2 |x - h|^2``, ``V' <= -d3 V + sigma_w``.
    mu : strong convexity of ``u -> phi(u) + psi(h(u))``.
    l_u, l_x, l_hu : Lipschitz constants of ``grad phi``, ``grad psi`` and ``h``.
    sigma_w : the disturbance term ``sigma_w(sup |w'|)`` (enters the corrected bound as its square root).
    drift : ``sup_k |u*_{k+1} - u*_k|``.
    eps : perception error bound ``eps_hat + eps_bar``.
    z0 : ``|z_0|``.
    tau, eta : sampling period and step size.
    sources : name -> where the value came from (``"config"``, ``"derived: ..."``, ``"log: ..."``).
    unicycle_kappa : when ``d3`` is the unicycle's equivalent rate ``2 J(kappa tau) / tau``, the
        gain ``kappa``: the smallest Schur ``tau`` is then found through ``J`` instead of the
        exponential closed form.
    """

    d1: float
    d2: float
    d3: float
    mu: float
    l_u: float
    l_x: float
    l_hu: float
    sigma_w: float
    drift: float
    eps: float
    z0: float
    tau: float
    eta: float
    sources: Mapping[str, str] = field(default_factory=dict)
    unicycle_kappa: float | None = None
    l_F: float = 0.0
    l_self: float | None = None
    jump: float = 0.0
    h_shift: float = 0.0

    @classmethod
    def from_mapping(cls, values: Mapping[str, float | None], tau: float, eta: float,
                     sources: Mapping[str, str] | None = None, unicycle_kappa: float | None = None,
                     where: str = "bounds.constants", h_shift: float = 0.0) -> "BoundInputs":
        """Validate and build; raises :class:`ConfigError` with one line per problem.

        A missing constant names ``--derive`` as the fix; non-positive ``d1, d2, d3, tau, eta``
        and negative or non-finite others are errors. ``eta`` outside ``(0, 2 mu / l^2)`` is not
        an input error: it is a verdict of :func:`compute_report`. :data:`PERCEPTION_NAMES` may be
        left out: ``l_F = jump = 0`` and ``l_self = l_x`` (a free space that does not move with the
        estimate; the caller decides whether that is true).
        """
        problems = []
        vals: dict[str, float] = {}
        for name in CONSTANT_NAMES + PERCEPTION_NAMES:
            v = values.get(name)
            if v is None:
                if name in PERCEPTION_NAMES:
                    continue
                problems.append(
                    f"{where}.{name}: missing; give it in the config (or --set {where}.{name}=VALUE) "
                    "or pass --derive to derive it from the plant and cost"
                )
                continue
            v = float(v)
            if not math.isfinite(v):
                problems.append(f"{where}.{name}: must be finite (got {v})")
            elif name in ("d1", "d2", "d3") and v <= 0:
                problems.append(f"{where}.{name}: must be > 0 (got {v:.6g})")
            elif v < 0:
                problems.append(f"{where}.{name}: must be >= 0 (got {v:.6g})")
            vals[name] = v
        for _name, v, place in (("tau", tau, "simulation.tau"), ("eta", eta, "controller.eta")):
            if not (math.isfinite(v) and v > 0):
                problems.append(f"{place}: must be > 0 (got {v})")
        if problems:
            raise ConfigError(*problems)
        src = {name: (sources or {}).get(name, "config") for name in CONSTANT_NAMES}
        defaults = {"l_F": "default: 0 (F_k does not move with the estimate)",
                    "l_self": "default: l_x (F_k does not move with the estimate)",
                    "jump": "default: 0 (no discontinuous free space)"}
        for name in PERCEPTION_NAMES:
            src[name] = (sources or {}).get(name, "config") if name in vals else defaults[name]
        src["tau"] = "config: simulation.tau"
        src["eta"] = "config: controller.eta"
        return cls(**vals, tau=float(tau), eta=float(eta), sources=src, unicycle_kappa=unicycle_kappa,
                   h_shift=float(h_shift))

    def values(self) -> dict[str, float]:
        out = {name: getattr(self, name) for name in CONSTANT_NAMES}
        out.update(l_F=self.l_F, l_self=self.l_e("tight"), jump=self.jump)
        out.update(tau=self.tau, eta=self.eta)
        return out

    def l_e(self, variant: str) -> float:
        """The perception error's coefficient: ``|grad psi(x_hat; F(x_hat)) - grad psi(r; F(r))| <= l_e |x_hat - r| + jump``.

        corrected: the split ``l_x + l_F`` (THEORY.md's addendum); tight: ``min(l_self, l_x + l_F)``
        (the total derivative of ``r -> grad psi(r; F(r))``); printed: the paper's ``l_x``.
        """
        if variant == "printed":
            return self.l_x
        split = self.l_x + self.l_F
        if variant == "corrected":
            return split
        return min(split, self.l_x if self.l_self is None else self.l_self)

    @property
    def beta(self) -> float:
        """Between samples: ``|z(t)| <= bound_k + beta`` on ``[t_k, t_k+1)`` (docs/theory.md, Theorem 2).

        ``W(t)^2 <= W_k^2 + (t - t_k) sigma_w`` gives ``sqrt(tau sigma_w / d1)``; ``h_shift`` is
        how far ``h(u_k, w(t))`` moves in one interval (a varying ``w``).
        """
        return math.sqrt(self.tau * self.sigma_w / self.d1) + self.h_shift

    @property
    def l(self) -> float:  # noqa: E743 - the paper's name
        """``l = l_u + l_hu^2 l_x``: Lipschitz constant of the composite gradient."""
        return self.l_u + self.l_hu ** 2 * self.l_x

    @property
    def e(self) -> float:
        """``exp(-d3 tau / 2)``: contraction of ``W`` over one interval with ``u`` held."""
        return math.exp(-self.d3 * self.tau / 2)

    @property
    def c_w(self) -> float:
        """``c_w = exp(-d3 tau / 2) sqrt(d2 / d1)``: sampled contraction including the jump of ``u``."""
        return self.e * math.sqrt(self.d2 / self.d1)

    @property
    def c_P_squared(self) -> float:
        return 1.0 - self.eta * (2.0 * self.mu - self.eta * self.l ** 2)

    @property
    def c_P(self) -> float | None:
        """``sqrt(1 - eta (2 mu - eta l^2))`` or None where the radicand is negative (``mu > l``)."""
        s = self.c_P_squared
        return math.sqrt(s) if s >= 0 else None

    @property
    def X(self) -> float:
        return self.eta * self.l_x * self.l_hu ** 2


# --------------------------------------------------------------------------- linear algebra


def spectral_norm(M: np.ndarray) -> np.ndarray:
    """Largest singular value of each matrix of a batch ``(..., p, q)`` (a vector: its 2-norm)."""
    M = np.asarray(M, dtype=np.float64)
    if M.ndim == 1:
        return np.linalg.norm(M)
    return np.linalg.norm(M, ord=2, axis=(-2, -1))


def _norm2x2(M: np.ndarray) -> np.ndarray:
    """Closed-form spectral norm of a batch of 2x2 matrices ``(N, 2, 2)``."""
    f2 = np.einsum("nij,nij->n", M, M)
    det = M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] * M[:, 1, 0]
    disc = np.maximum(f2 * f2 - 4.0 * det * det, 0.0)
    return np.sqrt(np.maximum((f2 + np.sqrt(disc)) / 2.0, 0.0))


def spectral_radius(M: np.ndarray) -> float:
    """``rho(M) = max |eigenvalue|``."""
    return float(np.max(np.abs(np.linalg.eigvals(np.asarray(M, dtype=np.float64)))))


def schur_2x2(M: np.ndarray) -> tuple[bool, float]:
    """Schur test of a nonnegative 2x2 ``[[a, b], [c, d]]``: ``rho < 1`` iff ``a < 1`` and ``(1-a)(1-d) > bc``.

    Returns ``(schur, (1 - a)(1 - d) - b c)``; the second is the algebraic margin of the test.
    """
    a, b = float(M[0, 0]), float(M[0, 1])
    c, d = float(M[1, 0]), float(M[1, 1])
    margin = (1 - a) * (1 - d) - b * c
    return bool(a < 1 and d < 1 and margin > 0), margin


def power_norms(M: np.ndarray, kmax: int = K_MAX) -> tuple[np.ndarray, float]:
    """``log |B^k|`` for ``k = 0..kmax`` with ``B = M / s``, and the scale ``s`` (``log|M^k| = . + k log s``).

    ``s = max(rho(M), 1e-3 |M|)``, so the normalized powers neither overflow nor underflow
    over long horizons (``rho(B) <= 1`` and ``|B| <= 1000``). The powers are formed by doubling, in batches.
    """
    M = np.asarray(M, dtype=np.float64)
    rho = spectral_radius(M)
    # rho tiny against |M| (nearly nilpotent) would make M / rho overflow: floor the scale.
    s = max(rho, 1e-3 * float(spectral_norm(M))) or 1.0
    B = M / s
    pw = np.empty((kmax + 1, 2, 2))
    pw[0] = np.eye(2)
    n = 1
    step = B.copy()
    while n <= kmax:
        m = min(n, kmax + 1 - n)
        pw[n:n + m] = pw[:m] @ step
        n += m
        step = step @ step
    with np.errstate(divide="ignore"):
        logs = np.log(_norm2x2(pw))
    return logs, s


def r_of_cs(M: np.ndarray, cs: np.ndarray, logs: tuple[np.ndarray, float] | None = None
            ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`r_of_c` for an array of ``c`` at once: ``(r (n,), K (n,))`` with ``K = -1`` (and ``r = inf``) where none."""
    logn, s = logs if logs is not None else power_norms(M)
    cs = np.atleast_1d(np.asarray(cs, dtype=np.float64))
    k = np.arange(logn.shape[0])[:, None]
    lr = logn[:, None] + k * (math.log(s) - np.log(cs))[None, :]
    # A small margin below 1 so that rounding in the powers cannot make |A^K| slightly > 1.
    hit = lr[1:] <= -1e-12
    found = hit.any(axis=0)
    K = np.where(found, np.argmax(hit, axis=0) + 1, -1)
    masked = np.where(k < np.where(found, K, 0)[None, :], lr, -np.inf)
    r = np.where(found, np.exp(np.max(masked, axis=0)), np.inf)
    return r, K


def r_of_c(M: np.ndarray, c: float, logs: tuple[np.ndarray, float] | None = None) -> tuple[float, int | None]:
    """``r(c) = sup_k |M^k| / c^k`` exactly, and the certificate index ``K``.

    With ``A = M / c``, ``K`` is the first ``k >= 1`` with ``|A^K| <= 1``; every power is then
    bounded by one of ``A^0 .. A^(K-1)`` (write ``k = qK + j``: ``|A^k| <= |A^K|^q |A^j|``), so
    ``r(c) = max_{0 <= j < K} |A^j|``; ``r >= |A^0| = 1``. Returns ``(inf, None)`` when no such
    ``K <= K_MAX`` exists (``c <= rho`` or ``c`` too close to ``rho``).
    """
    r, K = r_of_cs(M, np.array([c]), logs)
    return (float(r[0]), int(K[0])) if K[0] > 0 else (math.inf, None)


def choose_c(M: np.ndarray, objective: Callable[[float, float], float]) -> tuple[float, float, int | None]:
    """Pick ``c`` in ``(rho, 1)`` minimising ``objective(r(c), c)``; returns ``(c, r, K)``.

    A coarse logit-spaced grid over ``(rho, 1)`` then a finer grid around the best point.
    Any ``c`` in the interval gives a valid bound; the search only makes it smaller. The
    powers are taken to 256 first: where every ``c`` of a grid finds its certificate index
    there, ``r(c)`` equals the full ``K_MAX`` computation.
    """
    rho = spectral_radius(M)
    if not rho < 1:
        return math.nan, math.inf, None
    short = power_norms(M, 256)

    def evaluate(ts: np.ndarray) -> tuple[float, float, float, int | None]:
        cs = rho + (1 - rho) * ts
        cs = cs[(cs > rho) & (cs < 1)]
        r, K = r_of_cs(M, cs, short)
        miss = K < 0
        if miss.any():  # only the c close to rho need more powers
            r[miss], K[miss] = r_of_cs(M, cs[miss], power_norms(M))
        vals = np.array([objective(float(ri), float(ci)) if ki > 0 else math.inf for ri, ci, ki in zip(r, cs, K)])
        if vals.size == 0 or not np.isfinite(vals).any():
            return math.inf, math.nan, math.inf, None
        i = int(np.argmin(vals))
        return float(vals[i]), float(cs[i]), float(r[i]), int(K[i])

    ts = 1.0 / (1.0 + np.exp(-np.linspace(-12, 12, 97)))
    val, c, r, K = evaluate(ts)
    if K is None:
        return math.nan, math.inf, None
    t0 = (c - rho) / (1 - rho)
    logit = math.log(t0 / (1 - t0))
    fine = 1.0 / (1.0 + np.exp(-np.linspace(logit - 0.3, logit + 0.3, 61)))
    val2, c2, r2, K2 = evaluate(fine)
    if K2 is not None and val2 < val:
        c, r, K = c2, r2, K2
    return c, r, K


def lyapunov_r(M: np.ndarray, c: float) -> float:
    """A looser but valid ``r``: ``sqrt(cond X)`` with ``A^T X A - X = -I``, ``A = M / c`` (cross-check).

    ``|A^k v|_X <= |v|_X`` since ``A^T X A < X``, so ``|A^k| <= sqrt(lambda_max(X) / lambda_min(X))``.
    """
    from scipy.linalg import solve_discrete_lyapunov

    A = np.asarray(M, dtype=np.float64) / c
    X = solve_discrete_lyapunov(A.T, np.eye(2))
    ev = np.linalg.eigvalsh((X + X.T) / 2)
    if ev[0] <= 0:
        return math.inf
    return float(math.sqrt(ev[-1] / ev[0]))


# --------------------------------------------------------------------------- the theorem's matrices


def theorem_matrices(variant: str, inp: BoundInputs) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(M1, M2, M3)`` of a variant, or None where ``c_P`` is undefined.

    printed (paper, Theorem 1, ``l_hx`` read as ``l_hu``)::

        M1 = [[c_P, eta l_x l_hu c_w / sqrt d1], [c_w l_hu sqrt d1 (1 + c_P), c_w (1 + c_w eta l_x l_hu^2)]]
        M2 = [[1, eta l_x l_hu], [c_w l_hu sqrt d1 (c_P + 1), c_w sqrt d1 l_hu eta l_x l_hu]]
        M3 = [[c_w eta l_x l_hu^2 (sqrt tau + 1)], [eta l_x l_hu sqrt tau / sqrt d1]]

    corrected and tight: see the module docstring.
    """
    c_P = inp.c_P
    if c_P is None:
        return None
    if variant in ("corrected", "tight"):
        M1b, M2b, M3b, _ = corrected_matrices(inp, inp.l_x, inp.l_e(variant))
        return M1b, M2b, M3b[:, None]
    eta, l_x, l_hu, d1, tau = inp.eta, inp.l_x, inp.l_hu, inp.d1, inp.tau
    c_w = inp.c_w
    sd1, st = math.sqrt(d1), math.sqrt(tau)
    if variant == "printed":
        M1 = [[c_P, eta * l_x * l_hu * c_w / sd1],
              [c_w * l_hu * sd1 * (1 + c_P), c_w * (1 + c_w * eta * l_x * l_hu ** 2)]]
        M2 = [[1.0, eta * l_x * l_hu],
              [c_w * l_hu * sd1 * (c_P + 1), c_w * sd1 * l_hu * eta * l_x * l_hu]]
        M3 = [[c_w * eta * l_x * l_hu ** 2 * (st + 1)], [eta * l_x * l_hu * st / sd1]]
    else:
        raise ValueError(f"unknown variant {variant!r}; expected one of {', '.join(VARIANTS)}")
    return np.array(M1), np.array(M2), np.array(M3)


def corrected_matrices(inp: BoundInputs, l_x, l_e) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``M1 (..., 2, 2)``, ``M2 (..., 2, 2)``, ``M3 (..., 2)``, ``M4 (..., 2)`` of the corrected recursion.

    ``l_x`` and ``l_e`` may be arrays (one per sample: the a posteriori recursion) or scalars;
    the other constants come from ``inp``. ``c_P`` uses ``l = l_u + l_hu^2 l_x`` (NaN where its
    radicand is negative)::

        M1 = [[c_P, eta l_x l_hu e / sqrt d1], [sqrt d2 l_hu (1 + c_P), c_w (1 + eta l_x l_hu^2)]]
        M2 = [[c_P, eta l_e l_hu], [sqrt d2 l_hu (1 + c_P), sqrt d2 eta l_e l_hu^2]]
        M3 = [eta l_x l_hu sqrt(tau) / sqrt d1, sqrt(d2 / d1) (1 + eta l_x l_hu^2) sqrt(tau)]
        M4 = [eta l_hu, sqrt d2 eta l_hu^2]
    """
    l_x = np.asarray(l_x, dtype=np.float64)
    l_e = np.asarray(l_e, dtype=np.float64)
    eta, l_hu, d1, d2, tau = inp.eta, inp.l_hu, inp.d1, inp.d2, inp.tau
    sd1, sd2, st = math.sqrt(d1), math.sqrt(d2), math.sqrt(tau)
    lip = inp.l_u + l_hu ** 2 * l_x
    rad = 1.0 - eta * (2.0 * inp.mu - eta * lip ** 2)
    with np.errstate(invalid="ignore"):
        c_P = np.where(rad >= 0, np.sqrt(np.maximum(rad, 0.0)), np.nan)
    X = eta * l_x * l_hu ** 2
    shape = np.broadcast(l_x, l_e).shape
    M1 = np.empty(shape + (2, 2))
    M1[..., 0, 0] = c_P
    M1[..., 0, 1] = eta * l_x * l_hu * inp.e / sd1
    M1[..., 1, 0] = sd2 * l_hu * (1 + c_P)
    M1[..., 1, 1] = inp.c_w * (1 + X)
    M2 = np.empty(shape + (2, 2))
    M2[..., 0, 0] = c_P
    M2[..., 0, 1] = eta * l_e * l_hu
    M2[..., 1, 0] = sd2 * l_hu * (1 + c_P)
    M2[..., 1, 1] = sd2 * eta * l_e * l_hu ** 2
    M3 = np.empty(shape + (2,))
    M3[..., 0] = eta * l_x * l_hu * st / sd1
    M3[..., 1] = math.sqrt(d2 / d1) * (1 + X) * st
    M4 = np.broadcast_to(jump_column(inp), shape + (2,)).copy()
    return M1, M2, M3, M4


def jump_column(inp: BoundInputs) -> np.ndarray:
    """``M4``: how an additive gradient error ``j`` (``jump``) drives ``omega``: ``[eta l_hu, sqrt(d2) eta l_hu^2]``.

    The perception error enters the gradient step as ``eta l_hu (l_e |e| + j)`` and the jump of
    ``u`` carries it into ``W`` with ``sqrt(d2) l_hu``, exactly as M2's second column (which is
    ``l_e`` times this one).
    """
    return np.array([inp.eta * inp.l_hu, math.sqrt(inp.d2) * inp.eta * inp.l_hu ** 2])


def output_matrices(inp: BoundInputs) -> tuple[np.ndarray, np.ndarray]:
    """``P``, ``Q`` with ``(|x - x*|, |u - u*|) <= P omega`` and ``omega_0 <= Q (|x_0 - x*_0|, |u_0 - u*_0|)``.

    ``|x - x*| <= |x - h(u)| + |h(u) - h(u*)| <= W / sqrt d1 + l_hu |u - u*|`` and
    ``W_0 <= sqrt d2 |x_0 - h(u_0)| <= sqrt d2 (|x_0 - x*_0| + l_hu |u_0 - u*_0|)``.
    """
    P = np.array([[inp.l_hu, 1 / math.sqrt(inp.d1)], [1.0, 0.0]])
    Q = np.array([[0.0, 1.0], [math.sqrt(inp.d2), math.sqrt(inp.d2) * inp.l_hu]])
    return P, Q


# --------------------------------------------------------------------------- thresholds


def c_star(variant: str, g: float) -> float:
    """Largest ``c_w`` for which some ``eta`` makes M1 Schur, ``g = mu / (2 l_x l_hu^2)``.

    Schur iff ``(1 - c_P)(1 - c_w) > 2 eta l_x l_hu^2 c_w`` (corrected) or ``... > 2 eta l_x
    l_hu^2 c_w^2`` (printed); ``sup_eta (1 - c_P) / eta = mu`` (as ``eta -> 0``) gives
    corrected ``c* = g / (1 + g)``, printed ``c* = (-g + sqrt(g^2 + 4 g)) / 2``.
    """
    if math.isinf(g):
        return 1.0
    if variant == "printed":
        return (-g + math.sqrt(g * g + 4 * g)) / 2
    return g / (1 + g)


def _kappa_ratio(variant: str, c_w: float, L: float) -> float:
    if c_w >= 1:
        return math.inf
    return 2 * L * (c_w ** 2 if variant == "printed" else c_w) / (1 - c_w)


def eta_max_schur(variant: str, inp: BoundInputs) -> float | None:
    """For the given ``tau``, the supremum of the ``eta`` for which M1 is Schur (None: no ``eta``).

    The Schur test reads ``1 - c_P(eta) > k eta`` with ``k = 2 L c_w / (1 - c_w)`` (printed:
    ``c_w^2``), ``L = l_x l_hu^2``. ``1 - c_P`` is concave with slope ``mu`` at 0, so the set is
    ``(0, eta_max)`` when ``k < mu``, and squaring ``1 - k eta = c_P`` gives
    ``eta_max = 2 (mu - k) / (l^2 - k^2)``.
    """
    L = inp.l_x * inp.l_hu ** 2
    k = _kappa_ratio(variant, inp.c_w, L)
    mu, lip = inp.mu, inp.l
    if not k < mu or mu > lip or not math.isfinite(lip):
        return None
    if lip == 0:
        return math.inf
    return 2 * (mu - k) / (lip * lip - k * k)


def tau_min_schur(variant: str, inp: BoundInputs) -> float | None:
    """The infimum of the ``tau`` for which some ``eta`` makes M1 Schur (None: no ``tau`` works).

    Exponential contraction: ``c_w(tau) < c*`` iff ``tau > (log(d2/d1) - 2 log c*) / d3``.
    Unicycle (``inp.unicycle_kappa``): ``exp(-J(kappa tau)) < c*`` iff ``J(kappa tau) > -log c*``,
    solved by bisection on the non-decreasing ``J``.
    """
    L = inp.l_x * inp.l_hu ** 2
    if inp.mu <= 0 or inp.mu > inp.l or not math.isfinite(L):
        return None
    g = math.inf if L == 0 else inp.mu / (2 * L)
    cs = c_star(variant, g)
    if cs >= 1:
        return 0.0
    if inp.unicycle_kappa is not None:
        T = unicycle_tau_for_J(-math.log(cs))
        return T / inp.unicycle_kappa
    return max(0.0, (math.log(inp.d2 / inp.d1) - 2 * math.log(cs)) / inp.d3)



# --------------------------------------------------------------------------- reports


@dataclass(frozen=True)
class VariantReport:
    """One variant of Theorem 1 evaluated; fields are None where the variant certifies nothing.

    Attributes
    ----------
    name : 'printed', 'corrected' or 'tight'.
    M1, M2, M3 : the matrices (None where ``c_P`` is undefined).
    rho, schur, schur_margin : spectral radius of M1, whether it is < 1, and ``1 - rho``.
    r_M1, c_M1, K : ``|M1^k| <= r c^k`` for all k, exact with certificate index ``K``.
    r_lyap : the discrete-Lyapunov ``r`` at the same ``c`` (valid, looser: a cross-check).
    b : the asymptotic gain (printed: ``r c / (m1 (1 + c))``; corrected: ``N1 r / (1 - c)``;
        tight: ``|P (I - M1)^-1|``).
    N1, N2 : ``|P|``, ``|Q|`` (corrected and tight).
    transient : the transient term at ``k = 0``.
    asymptotic : the constant term of the bound.
    bound : the bound on ``|z_k|`` for ``k = 0..K_seq``.
    certified : the variant gives a bound; ``reason`` says why not otherwise.
    """

    __repr__ = short_repr

    name: str
    M1: np.ndarray | None
    M2: np.ndarray | None
    M3: np.ndarray | None
    rho: float | None
    schur: bool
    schur_margin: float | None
    r_M1: float | None
    c_M1: float | None
    K: int | None
    r_lyap: float | None
    b: float | None
    N1: float | None
    N2: float | None
    transient: float | None
    asymptotic: float | None
    bound: np.ndarray | None
    certified: bool
    reason: str
    l_e: float | None = None
    beta: float = 0.0

    def between(self) -> np.ndarray | None:
        """The bound on ``|z(t)|`` for ``t`` in ``[t_k, t_k+1)``: ``bound_k + beta`` (docs/theory.md, Theorem 2)."""
        return None if self.bound is None else self.bound + self.beta

    def to_dict(self) -> dict[str, Any]:
        def mat(M):
            return None if M is None else [[float(v) for v in row] for row in M]

        return {
            "M1": mat(self.M1), "M2": mat(self.M2), "M3": mat(self.M3),
            "rho": _num(self.rho), "schur": self.schur, "schur_margin": _num(self.schur_margin),
            "r_M1": _num(self.r_M1), "c_M1": _num(self.c_M1), "K": self.K, "r_lyap": _num(self.r_lyap),
            "b": _num(self.b), "N1": _num(self.N1), "N2": _num(self.N2),
            "transient": _num(self.transient), "asymptotic": _num(self.asymptotic),
            "bound": None if self.bound is None else [float(v) for v in self.bound],
            "certified": self.certified, "reason": self.reason,
            "l_e": _num(self.l_e), "between_samples": {"beta": _num(self.beta),
                                                       "meaning": "|z(t)| <= bound_k + beta on [t_k, t_k+1)"},
        }


def _num(v: float | None) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


@dataclass(frozen=True)
class BoundReport:
    """Theorem 1 for one set of constants: shared quantities, the paper's conditions, each variant.

    ``conditions`` holds ``tau_condition`` (the paper's ``tau > log(d2/d1)/d3``), ``eta_condition``
    (``0 < eta < 2 mu / l^2``), ``tau_min_schur`` and ``eta_max_schur`` per variant family and
    ``schur_margin`` per variant; ``warnings`` lists inconsistent constants.
    """

    __repr__ = short_repr

    inputs: BoundInputs
    l: float  # noqa: E741 - the paper's name
    c_w: float
    c_P: float | None
    e: float
    m1: float
    m2: float
    conditions: dict[str, Any]
    variants: dict[str, VariantReport]
    warnings: tuple[str, ...]
    selected: str = "corrected"

    @property
    def certified(self) -> bool:
        """Whether the selected variant certifies a bound (``all``: the corrected one decides)."""
        name = "corrected" if self.selected == "all" else self.selected
        return self.variants[name].certified

    def verdict_lines(self) -> list[str]:
        """Why the deciding variant certifies nothing, one line each (empty when certified)."""
        name = "corrected" if self.selected == "all" else self.selected
        v = self.variants[name]
        return [] if v.certified else [f"{name}: {v.reason}"]

    def to_dict(self) -> dict[str, Any]:
        inp = self.inputs
        out: dict[str, Any] = {
            "variant": self.selected,
            "certified": self.certified,
            "c_w": _num(self.c_w), "c_P": _num(self.c_P), "l": _num(self.l),
            "m1": _num(self.m1), "m2": _num(self.m2), "e": _num(self.e),
            "constants": {name: {"value": float(val), "source": inp.sources.get(name, "config")}
                          for name, val in inp.values().items()},
            "conditions": self.conditions,
            "warnings": list(self.warnings),
        }
        for name, v in self.variants.items():
            out[name] = v.to_dict()
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, allow_nan=False)


_UNCERTIFIED = dict(r_M1=None, c_M1=None, K=None, r_lyap=None, b=None, N1=None, N2=None, transient=None,
                    asymptotic=None, bound=None, certified=False)


def _failed_conditions(name: str, inp: BoundInputs, rho: float) -> list[str]:
    """Why a variant certifies nothing at these constants (empty: its conditions hold)."""
    problems = []
    c_P = inp.c_P
    if c_P >= 1:
        problems.append(
            f"c_P = {c_P:.4g} >= 1: the gradient step does not contract (eta = {inp.eta:.4g} is outside "
            f"(0, 2 mu / l^2) = (0, {2 * inp.mu / inp.l ** 2 if inp.l > 0 else math.inf:.4g}))")
    if not rho < 1:
        fam = "printed" if name == "printed" else "corrected"
        tmin = tau_min_schur(fam, inp)
        emax = eta_max_schur(fam, inp)
        hint = ("no tau makes it Schur" if tmin is None else f"some eta works only for tau > {tmin:.4g} s "
                f"(tau = {inp.tau:.4g} s)")
        hint += "; " + ("no eta works at this tau" if emax is None else
                        f"at this tau it is Schur for eta < {emax:.4g} (eta = {inp.eta:.4g})")
        problems.append(f"M1 is not Schur: rho(M1) = {rho:.6g} >= 1 (margin 1 - rho = {1 - rho:.4g}); {hint}")
    if name == "printed":
        tc = inp.tau - math.log(inp.d2 / inp.d1) / inp.d3
        if not tc > 0:
            problems.append(f"the paper's condition tau > log(d2/d1)/d3 fails by {-tc:.4g} s")
    return problems


def _printed_bound(inp: BoundInputs, M1, M2, M3, ks: np.ndarray, m1: float, m2: float, c: float, r: float):
    """The paper's bound: ``(r m2 / m1) c^(k+1) |z_0| + b |M3| sigma_w + b |M2| |nu|``, ``b = r c / (m1 (1 + c))``."""
    nu = math.hypot(inp.drift, inp.eps)
    b = r * c / (m1 * (1 + c))
    asym = b * float(spectral_norm(M3)) * inp.sigma_w + b * float(spectral_norm(M2)) * nu
    return b, r * m2 / m1 * c * inp.z0, asym, r * m2 / m1 * c ** (ks + 1) * inp.z0 + asym


def _corrected_bound(inp: BoundInputs, M2, M3, ks: np.ndarray, N1: float, N2: float, c: float, r: float):
    """``N1 N2 r c^k |z_0| + (N1 r / (1 - c)) (|M2| |nu| + |M3| sqrt(sigma_w) + |M4| jump)``."""
    nu = math.hypot(inp.drift, inp.eps)
    b = N1 * r / (1 - c)
    trans0 = N1 * N2 * r * inp.z0
    asym = b * (float(spectral_norm(M2)) * nu + float(spectral_norm(M3)) * math.sqrt(inp.sigma_w)
                + float(np.linalg.norm(jump_column(inp))) * inp.jump)
    return b, trans0, asym, trans0 * c ** ks + asym


def _tight_bound(inp: BoundInputs, M1, M2, M3, k_seq: int, P, Q):
    """``|P M1^k Q| |z_0| + |P (I - M1)^-1 (M2 nu + M3 sqrt(sigma_w) + M4 jump)|``: the recursion summed exactly."""
    inv = np.linalg.inv(np.eye(2) - M1)
    b = float(spectral_norm(P @ inv))
    drive = (M2 @ np.array([inp.drift, inp.eps]) + M3[:, 0] * math.sqrt(inp.sigma_w)
             + jump_column(inp) * inp.jump)
    asym = float(np.linalg.norm(P @ inv @ drive))
    pw = np.empty((k_seq + 1, 2, 2))
    pw[0] = np.eye(2)
    for j in range(1, k_seq + 1):
        pw[j] = pw[j - 1] @ M1
    trans = _norm2x2(P @ pw @ Q) * inp.z0
    return b, float(trans[0]), asym, trans + asym


def _variant(name: str, inp: BoundInputs, k_seq: int, m1: float, m2: float) -> VariantReport:
    """One variant: its matrices, the conditions, ``r(c)`` at the best ``c`` and the bound sequence."""
    mats = theorem_matrices(name, inp)
    if mats is None:
        return VariantReport(name=name, M1=None, M2=None, M3=None, rho=None, schur=False, schur_margin=None,
                             reason=(f"c_P is undefined: 1 - eta (2 mu - eta l^2) = {inp.c_P_squared:.4g} < 0, which "
                                     f"needs mu > l (mu = {inp.mu:.4g}, l = {inp.l:.4g}); the constants are "
                                     "inconsistent"), **_UNCERTIFIED)
    M1, M2, M3 = mats
    if not (np.all(np.isfinite(M1)) and np.all(np.isfinite(M2)) and np.all(np.isfinite(M3))):
        bad = [n for n, v in inp.values().items() if not math.isfinite(v)]
        return VariantReport(name=name, M1=M1, M2=M2, M3=M3, rho=None, schur=False, schur_margin=None,
                             reason=f"{', '.join(bad) or 'a constant'} is infinite (a slack reached 0: the barrier is "
                                    "undefined there)", **_UNCERTIFIED)
    rho = spectral_radius(M1)
    base = dict(M1=M1, M2=M2, M3=M3, rho=rho, schur=rho < 1, schur_margin=1 - rho, l_e=inp.l_e(name),
                beta=0.0 if name == "printed" else inp.beta)
    problems = _failed_conditions(name, inp, rho)
    if problems:
        return VariantReport(name=name, **base, **_UNCERTIFIED, reason="; ".join(problems))
    ks = np.arange(k_seq + 1)
    P, Q = output_matrices(inp)
    N1, N2 = float(spectral_norm(P)), float(spectral_norm(Q))
    objective = (lambda r, c: r * c / (m1 * (1 + c))) if name == "printed" else (lambda r, c: r / (1 - c))
    c, r, K = choose_c(M1, objective)
    if K is None:
        return VariantReport(name=name, **base, **_UNCERTIFIED,
                             reason=f"rho(M1) = {rho:.8g} is so close to 1 that no certificate index "
                                    f"K <= {K_MAX} exists for any c in (rho, 1)")
    if name == "printed":
        b, trans0, asym, bound = _printed_bound(inp, M1, M2, M3, ks, m1, m2, c, r)
        N1 = N2 = None
    elif name == "corrected":
        b, trans0, asym, bound = _corrected_bound(inp, M2, M3, ks, N1, N2, c, r)
    else:
        b, trans0, asym, bound = _tight_bound(inp, M1, M2, M3, k_seq, P, Q)
    return VariantReport(name=name, **base, r_M1=r, c_M1=c, K=K, r_lyap=lyapunov_r(M1, c), b=b, N1=N1, N2=N2,
                         transient=trans0, asymptotic=asym, bound=np.asarray(bound, dtype=np.float64),
                         certified=True, reason="certified")


def compute_report(inp: BoundInputs, variant: str = "corrected", k: int = 100) -> BoundReport:
    """Evaluate Theorem 1 for ``inp``: every selected variant, the conditions and the thresholds.

    Parameters
    ----------
    inp : the constants.
    variant : 'printed', 'corrected', 'tight' or 'all'.
    k : the bound sequence is given for ``k = 0..k``.

    Notes
    -----
    ``eta`` outside ``(0, 2 mu / l^2)`` (``c_P >= 1``) or a non-Schur M1 are verdicts (the
    variant's ``certified`` is False, with the reason), never exceptions.
    """
    if variant not in VARIANTS + ("all",):
        raise ConfigError(f"bounds.variant: unknown variant {variant!r}; expected printed, corrected, tight or all")
    names = VARIANTS if variant == "all" else (variant,)
    lip = inp.l
    warnings = []
    if inp.d2 < inp.d1:
        warnings.append(f"d2 = {inp.d2:.4g} < d1 = {inp.d1:.4g}: d1 |x-h|^2 <= V <= d2 |x-h|^2 needs d1 <= d2")
    if inp.mu > lip:
        warnings.append(f"mu = {inp.mu:.4g} > l = l_u + l_hu^2 l_x = {lip:.4g}: strong convexity cannot exceed "
                        "the gradient's Lipschitz constant")
    if inp.c_P is None:
        warnings.append("c_P is undefined (1 - eta (2 mu - eta l^2) < 0)")
    m1 = min(1.0, math.sqrt(inp.d1))
    m2 = max(1.0, math.sqrt(inp.d2))
    variants = {name: _variant(name, inp, k, m1, m2) for name in names}
    tau_thr = math.log(inp.d2 / inp.d1) / inp.d3
    eta_up = 2 * inp.mu / lip ** 2 if lip > 0 else math.inf
    fams = sorted({"printed" if n == "printed" else "corrected" for n in names}, key=VARIANTS.index)
    conditions = {
        "tau_condition": {"holds": bool(inp.tau > tau_thr), "threshold": _num(tau_thr), "tau": inp.tau,
                          "margin": _num(inp.tau - tau_thr),
                          "meaning": "tau > log(d2/d1)/d3: only makes c_w < 1, not M1 Schur"},
        "eta_condition": {"holds": bool(0 < inp.eta < eta_up), "upper": _num(eta_up), "eta": inp.eta,
                          "margin": _num(eta_up - inp.eta), "meaning": "0 < eta < 2 mu / l^2, i.e. c_P < 1"},
        "tau_min_schur": {f: _num(tau_min_schur(f, inp)) for f in fams},
        "eta_max_schur": {f: _num(eta_max_schur(f, inp)) for f in fams},
        "schur_margin": {n: _num(v.schur_margin) for n, v in variants.items()},
    }
    return BoundReport(inputs=inp, l=lip, c_w=inp.c_w, c_P=inp.c_P, e=inp.e, m1=m1, m2=m2,
                       conditions=conditions, variants=variants, warnings=tuple(warnings), selected=variant)


# --------------------------------------------------------------------------- logs


@dataclass(frozen=True)
class LogComparison:
    """Simulated ``|z_k|`` against a bound sequence.

    ``max_ratio`` is the largest ``|z_k| / bound_k`` over every episode and sample;
    ``violations`` lists ``(episode, k, |z_k|, bound_k)`` wherever ``|z_k| > bound_k``.
    """

    variant: str
    max_ratio: float
    argmax: tuple[int, int]
    violations: tuple[tuple[int, int, float, float], ...]
    samples: int

    def to_dict(self) -> dict[str, Any]:
        return {"variant": self.variant, "max_ratio": _num(self.max_ratio), "argmax": list(self.argmax),
                "samples": self.samples, "violations": [
                    {"episode": e, "k": k, "z": z, "bound": b} for e, k, z, b in self.violations]}


def compare_with_log(variant: str, bound: np.ndarray, z_norm: np.ndarray, rtol: float = 1e-9) -> LogComparison:
    """Compare simulated errors ``z_norm (E, K+1)`` with ``bound (>= K+1,)``; non-finite samples are skipped."""
    z = np.atleast_2d(np.asarray(z_norm, dtype=np.float64))
    n = z.shape[1]
    if bound.shape[0] < n:
        raise ValueError(f"bound has {bound.shape[0]} samples, the log {n}")
    b = bound[:n][None, :]
    ok = np.isfinite(z)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(ok, z / b, -np.inf)
    flat = int(np.argmax(ratio))
    e, k = divmod(flat, n)
    viol = np.argwhere(ok & (z > b * (1 + rtol)))
    return LogComparison(
        variant=variant, max_ratio=float(ratio[e, k]) if ok.any() else math.nan, argmax=(int(e), int(k)),
        violations=tuple((int(i), int(j), float(z[i, j]), float(b[0, j])) for i, j in viol),
        samples=int(ok.sum()))


def drift_from_u_star(u_star: np.ndarray) -> float:
    """``sup_k |u*_{k+1} - u*_k|`` over every episode of ``u_star (E, K+1, m)`` (non-finite skipped)."""
    u = np.asarray(u_star, dtype=np.float64)
    if u.ndim == 2:
        u = u[None]
    d = np.linalg.norm(np.diff(u, axis=1), axis=-1)
    d = d[np.isfinite(d)]
    return float(d.max()) if d.size else 0.0



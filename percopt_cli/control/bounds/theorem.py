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

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from percopt_cli.control.bounds.contraction import unicycle_tau_for_J
from percopt_cli.core.errors import ConfigError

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


def corrected_matrices(inp: BoundInputs, l_x, l_e, sharp: bool = False
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``M1 (..., 2, 2)``, ``M2 (..., 2, 2)``, ``M3 (..., 2)``, ``M4 (..., 2)`` of the corrected recursion.

    ``l_x`` and ``l_e`` may be arrays (one per sample: the a posteriori recursion) or scalars;
    the other constants come from ``inp``. ``c_P`` uses ``l = l_u + l_hu^2 l_x`` (NaN where its
    radicand is negative)::

        M1 = [[c_P, eta l_x l_hu e / sqrt d1], [sqrt d2 l_hu (1 + c_P), c_w (1 + eta l_x l_hu^2)]]
        M2 = [[c_P, eta l_e l_hu], [sqrt d2 l_hu (1 + c_P), sqrt d2 eta l_e l_hu^2]]
        M3 = [eta l_x l_hu sqrt(tau) / sqrt d1, sqrt(d2 / d1) (1 + eta l_x l_hu^2) sqrt(tau)]
        M4 = [eta l_hu, sqrt d2 eta l_hu^2]

    ``sharp``: ``c_P = max(|1 - eta mu|, |1 - eta l|)``, the contraction of a gradient step on a
    C^2 cost whose Hessian lies in ``[mu, l]`` along the segment (the barrier is C^2 on the region);
    never larger than ``sqrt(1 - eta (2 mu - eta l^2))`` (docs/theory.md, "The a priori tube").
    """
    l_x = np.asarray(l_x, dtype=np.float64)
    l_e = np.asarray(l_e, dtype=np.float64)
    eta, l_hu, d1, d2, tau = inp.eta, inp.l_hu, inp.d1, inp.d2, inp.tau
    sd1, sd2, st = math.sqrt(d1), math.sqrt(d2), math.sqrt(tau)
    lip = inp.l_u + l_hu ** 2 * l_x
    rad = 1.0 - eta * (2.0 * inp.mu - eta * lip ** 2)
    with np.errstate(invalid="ignore"):
        c_P = np.where(rad >= 0, np.sqrt(np.maximum(rad, 0.0)), np.nan)
    if sharp:
        c_P = np.maximum(np.abs(1.0 - eta * inp.mu), np.abs(1.0 - eta * lip))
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

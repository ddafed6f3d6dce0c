"""Theorem 1's verdicts: each variant's report, the bound sequence and a run's ``|z_k|`` against it.

:func:`compute_report` evaluates the variants of :mod:`.theorem` at one set of constants
(:class:`VariantReport` per variant, :class:`BoundReport` for all); :func:`compare_with_log`
puts a simulated ``|z_k|`` against a bound sequence. Pure numpy; it never prints.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from percopt_cli.control.bounds.theorem import (
    K_MAX,
    VARIANTS,
    BoundInputs,
    _norm2x2,
    choose_c,
    eta_max_schur,
    jump_column,
    lyapunov_r,
    output_matrices,
    spectral_norm,
    spectral_radius,
    tau_min_schur,
    theorem_matrices,
)
from percopt_cli.core.errors import ConfigError
from percopt_cli.core.reprs import short_repr

__all__ = ["VariantReport", "BoundReport", "LogComparison", "compute_report", "compare_with_log", "drift_from_u_star"]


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



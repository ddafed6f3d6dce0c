"""In what sense the perception bound ``eps`` holds, and what that makes of the certificate (docs/theory.md).

Theorem 1 needs ``sup_zeta |p_hat(zeta) - p(zeta)| <= eps``. percopt states which of these it has:

* ``sup``: a supremum -- given by hand, guaranteed by the estimator (exact perception, bounded
  noise), or the largest error over a *stated finite set* (a model's calibration images: it says
  nothing of other images);
* ``conformal``: a split-conformal ``eps_hat`` at level ``1 - delta``: one fresh image's error is
  below it with probability at least ``1 - delta``, so over the ``K`` samples of an episode the
  bound holds with probability at least ``1 - K delta`` (union bound);
* ``a_posteriori``: the largest error a run actually saw (``--eps-from-log``): a check of that
  run, not a guarantee for another.

:func:`eps_from_meta` reads a model's ``model.json`` (as a dict): ``eps_hat`` (the split-conformal
bound at ``train.delta``: ``{eps_hat_m or value, delta, n_calibration}``), ``eps_hat_levels``
(issue 13: ``{"0.01": {delta, eps_hat_m, n_calibration, needed}, ...}``), ``metrics.calibration``
(``{n, max_m}``) and ``calibration`` or ``split`` (the calibration set's seed). A bare number
under ``eps_hat`` (an old layout) has no level: both kinds refuse it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from percopt_cli.core.errors import ModelError

__all__ = ["EPS_KINDS", "EpsSpec", "eps_from_meta"]

EPS_KINDS = ("sup", "conformal", "covering")
"""The kinds a config may ask for (``bounds.eps.kind``); ``a_posteriori`` comes from ``--eps-from-log``."""


@dataclass(frozen=True)
class EpsSpec:
    """The perception bound ``eps`` (position units), its kind, level and provenance.

    Attributes
    ----------
    value : metres.
    kind : ``sup``, ``conformal`` or ``a_posteriori``.
    source : where the value came from, in words.
    delta : ``conformal``: the per-sample miscoverage.
    n_set : the size of the finite set the value was computed on (calibration images, or samples).
    what : ``sup`` only: ``hand``, ``estimator`` (guaranteed by the estimator) or ``finite set``.
    """

    value: float
    kind: str
    source: str
    delta: float | None = None
    n_set: int | None = None
    what: str = "hand"

    @property
    def level(self) -> float | None:
        """``1 - delta`` for a conformal bound, 1 for a supremum, None a posteriori."""
        if self.kind in ("conformal", "covering"):
            return None if self.delta is None else 1.0 - self.delta
        return 1.0 if self.kind == "sup" else None

    def guarantee(self, K: int) -> str:
        """The statement the certificate makes with this ``eps`` over ``K`` samples, in one sentence."""
        if self.kind == "conformal":
            p = 1.0 - K * float(self.delta)
            head = (f"eps = {self.value:.4g} m is a split-conformal bound at level 1 - delta = {1 - self.delta:.6g} per "
                    f"sample ({self.n_set if self.n_set is not None else '?'} calibration images): ")
            if p <= 0:
                return head + (f"over K = {K} samples the union bound gives 1 - K delta = {p:.4g} <= 0, so no "
                               "probability is certified; lower bounds.eps.delta")
            return head + (f"the bound holds for all K = {K} samples with probability >= 1 - K delta = {p:.6g} "
                           "(union bound, images exchangeable with the calibration set)")
        if self.kind == "covering":
            p = 1.0 - K * float(self.delta)
            return (f"eps = {self.value:.4g} m over accepted estimates, checked per state on a covering of the a priori "
                    f"tube (P(error > eps | state) <= delta = {self.delta:g}, Clopper-Pearson upper limit): the bound "
                    f"holds for all K = {K} samples with probability >= 1 - K delta = {p:.6g} (union bound over fresh "
                    "renderings; no exchangeability assumed; the covering's resolution is the stated assumption)")
        if self.kind == "a_posteriori":
            return (f"a posteriori: eps = {self.value:.4g} m is the largest perception error this run saw; the bound "
                    "is checked on this run, not guaranteed for another")
        if self.what == "finite set":
            return (f"eps = {self.value:.4g} m is the largest error over a stated finite set ({self.n_set} images); the "
                    "bound holds whenever every perception error stays below it, which nothing guarantees for "
                    "other images")
        if self.what == "estimator":
            return f"eps = {self.value:.4g} m bounds every perception error (guaranteed by the estimator): the bound holds"
        return (f"eps = {self.value:.4g} m given by hand: the bound holds whenever every perception error stays "
                "below it")

    def to_dict(self, K: int) -> dict:
        return {"kind": self.kind, "value": float(self.value), "level": self.level, "delta": self.delta, "K": int(K),
                "n_set": self.n_set, "source": self.source, "guarantee": self.guarantee(K)}


def _number(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
        return None
    return float(v)


def _levels(meta: dict) -> dict[float, dict]:
    """Every conformal level the file states: ``{delta: record}``."""
    out: dict[float, dict] = {}
    levels = meta.get("eps_hat_levels")
    if isinstance(levels, dict):
        for rec in levels.values():
            if isinstance(rec, dict) and _number(rec.get("delta")) is not None:
                out[float(rec["delta"])] = rec
    top = meta.get("eps_hat")
    if isinstance(top, dict) and _number(top.get("delta")) is not None:
        out.setdefault(float(top["delta"]), top)
    return out


def _calibration_seed(meta: dict) -> Any:
    cal = meta.get("calibration")
    if isinstance(cal, dict) and "seed" in cal:
        return cal["seed"]
    split = meta.get("split")
    return split.get("seed") if isinstance(split, dict) else None


def eps_from_meta(meta: dict, path: str, kind: str, delta: float | None) -> EpsSpec:
    """The perception bound of ``kind`` (``sup`` or ``conformal``) that a model's ``model.json`` (``meta``) states, metres.

    ``sup``: the largest error over the calibration images (``metrics.calibration.max_m``), a
    supremum over that stated finite set. ``conformal``: ``eps_hat`` at ``delta`` (default the
    model's ``train.delta``). Raises ModelError naming what is missing (a level not in the file:
    the levels it has).
    """
    seed = _calibration_seed(meta)
    if kind == "sup":
        cal = (meta.get("metrics") or {}).get("calibration") if isinstance(meta.get("metrics"), dict) else None
        mx = _number(cal.get("max_m")) if isinstance(cal, dict) else None
        if mx is None:
            raise ModelError(f"{path}: no metrics.calibration.max_m (the largest calibration error) for bounds.eps.kind "
                             "sup; retrain, use bounds.eps.kind conformal, or give bounds.constants.eps")
        n = int(cal.get("n", 0)) or None
        return EpsSpec(value=mx, kind="sup", what="finite set", n_set=n,
                       source=f"model: {path} metrics.calibration.max_m: the largest error over its {n} calibration "
                              f"images (seed {seed})")
    levels = _levels(meta)
    if not levels:
        raise ModelError(f"{path}: no usable eps_hat (got {meta.get('eps_hat', (meta.get('metrics') or {}).get('eps_hat'))!r}"
                         "): no conformal level is stated; retrain, or give bounds.constants.eps")
    if delta is None:
        top = meta.get("eps_hat")
        delta = float(top["delta"]) if isinstance(top, dict) and _number(top.get("delta")) else max(levels)
    rec = next((r for d, r in levels.items() if math.isclose(d, delta, rel_tol=1e-9)), None)
    if rec is None:
        have = ", ".join(f"{d:g}" for d in sorted(levels, reverse=True))
        raise ModelError(f"{path}: no eps_hat at bounds.eps.delta = {delta:g} (levels in the file: {have}); set "
                         "bounds.eps.delta to one of them or retrain with that level")
    val = _number(rec.get("eps_hat_m", rec.get("value")))
    n = rec.get("n_calibration")
    if val is None:
        need = rec.get("needed")
        raise ModelError(f"{path}: eps_hat at delta = {delta:g} is missing: {n} calibration images are too few"
                         + (f" (it needs {need})" if need else "") + "; retrain with a larger calibration set")
    return EpsSpec(value=val, kind="conformal", delta=float(delta), n_set=int(n) if n is not None else None,
                   source=f"model: {path} eps_hat at delta = {delta:g} (split conformal, {n} calibration images, "
                          f"seed {seed})")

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
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["EPS_KINDS", "EpsSpec"]

EPS_KINDS = ("sup", "conformal")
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
        if self.kind == "conformal":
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

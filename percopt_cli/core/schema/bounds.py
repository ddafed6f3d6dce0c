"""Theorem 1's section: variant, constants and the sense of the perception bound."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from percopt_cli.core.schema.base import Section


class BoundConstants(Section):
    """Constants of Theorem 1; any left out come from --derive."""

    d1: float | None = Field(None, description="Lower Lyapunov constant: d1 |x - h|^2 <= V.")
    d2: float | None = Field(None, description="Upper Lyapunov constant: V <= d2 |x - h|^2.")
    d3: float | None = Field(None, description="Decay rate: V' <= -d3 V.")
    mu: float | None = Field(None, description="Strong convexity of the cost in u.")
    l_u: float | None = Field(None, description="Lipschitz constant of grad phi.")
    l_x: float | None = Field(None, description="Lipschitz constant of grad psi.")
    l_hu: float | None = Field(None, description="Lipschitz constant of h in u.")
    sigma_w: float | None = Field(None, description="Disturbance term sigma_w(sup |w'|).")
    drift: float | None = Field(None, description="sup_k |u*_{k+1} - u*_k|.")
    eps: float | None = Field(None, description="Perception error bound eps_hat + eps_bar, metres.")
    z0: float | None = Field(None, description="Initial error |z_0|.")
    l_F: float | None = Field(None, description="Lipschitz constant of r_hat -> grad psi(r; F(r_hat)) (0 without obstacles).")
    l_self: float | None = Field(None, description="Lipschitz constant of r -> grad psi(r; F(r)) (default l_x).")
    jump: float | None = Field(None, description="Largest jump of grad psi(r; F(r)) (an enclosure's medial axis; default 0).")


class EpsBoundConfig(Section):
    """In what sense the perception bound eps holds (docs/theory.md)."""

    kind: Literal["sup", "conformal"] = Field(
        "sup", description="sup: a supremum (by hand, the estimator's, or the largest error over a model's calibration "
                           "set); conformal: a split-conformal eps_hat at level 1 - delta per sample.")
    delta: float | None = Field(None, gt=0, lt=1, description="conformal: the per-sample miscoverage (default: the "
                                                            "model's train.delta); model.json must have eps_hat at it.")


class BoundsConfig(Section):
    """Theorem 1 as printed and as derived."""

    variant: Literal["printed", "corrected", "tight", "all"] = Field("corrected", description="Bound to report.")
    constants: BoundConstants = Field(default_factory=BoundConstants, description="Explicit constants.")
    eps: EpsBoundConfig = Field(default_factory=EpsBoundConfig, description="Kind and level of the perception bound.")
    delta: float = Field(0.05, gt=0, description="derivation's region: every slack the recursion uses is at least "
                                                 "delta, metres.")
    k: int = Field(100, ge=0, description="Length of the bound sequence.")

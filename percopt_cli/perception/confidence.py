"""How far to trust one estimate: a confidence in [0, 1] from the network's own outputs.

The heatmap head's estimate is a soft-argmax, ``p_hat = sum_k w_k l_k`` over the feature
map's locations ``k`` (weights ``w = softmax(h)``, located points ``l_k = c_k + s o_k``).
:func:`peak_mass` is the weight that lies near the estimate: ``sum_k w_k [|l_k - p_hat| <=
r]``. When the network hesitates between the vehicle and a red car, or a bridge's edge, the
weights split and the estimate falls between them: little weight is near it.

:func:`confidence` is what :class:`~percopt_cli.perception.estimators.NetworkEstimator`
reports (see docs/perception.md, "Confidence", for the measurements behind the choice).
Heads without a spatial distribution (``regress``) report 1.
"""

from __future__ import annotations

import torch

__all__ = ["confidence", "peak_mass", "window_mass", "RADIUS_PX"]

RADIUS_PX = 2.0
"""Radius (input pixels) around the estimate within which the soft-argmax weight counts as agreeing."""


def peak_mass(out: dict, radius: float = RADIUS_PX) -> torch.Tensor:
    """``(N,)``: the soft-argmax weight whose located points lie within ``radius`` px of the estimate."""
    if "prob" not in out:
        return torch.ones(out["pixel"].shape[0], dtype=out["pixel"].dtype, device=out["pixel"].device)
    d2 = ((out["loc"] - out["pixel"].unsqueeze(1)) ** 2).sum(-1)  # (N, K)
    return (out["prob"] * (d2 <= radius * radius)).sum(-1).clamp(0.0, 1.0)


def window_mass(out: dict) -> torch.Tensor:
    """``(N,)``: the heatmap's softmax weight inside the window the estimate used (``model.window``)."""
    return (out["prob"] * out["near"]).sum(-1).clamp(0.0, 1.0)


def confidence(out: dict) -> torch.Tensor:
    """The confidence :class:`NetworkEstimator` reports, ``(N,)`` in [0, 1].

    A windowed heatmap head (``model.window > 0``) reports :func:`window_mass`, every
    other head :func:`peak_mass`.
    """
    return window_mass(out) if "near" in out else peak_mass(out)

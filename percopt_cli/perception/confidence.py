"""How far to trust one estimate: a confidence in [0, 1] from the network's own outputs on two views.

The heatmap head's estimate is a soft-argmax, ``p_hat = sum_k w_k l_k`` over the feature
map's locations ``k`` (weights ``w = softmax(h)``, located points ``l_k = c_k + s o_k``).
Two signals, measured on fresh images (docs/perception.md, "Confidence"):

- **mass**: the heatmap weight that agrees with the estimate. For a windowed head
  (``model.window > 0``) :func:`window_mass`, the softmax weight inside the window the
  estimate used; otherwise :func:`peak_mass`, the weight whose located points lie within
  :data:`RADIUS_PX` of the estimate. A heatmap split between the vehicle and a red car or
  a bridge's edge has little weight near its estimate.
- **consistency**: the same network on the image shifted by half its stem stride
  (:func:`shifted`, edges replicated), the estimate shifted back: ``d = |p_hat(x) -
  (p_hat(shift(x)) - shift)|``. The shifted image falls on other patches of the stride-4
  grid, so a mistake that hangs on one alignment of the pixels -- a lane-mark dash
  taken for the white roof square, with all the heatmap's weight on it -- moves, while
  the vehicle stays where it is. This is what catches the *confident* gross errors the
  mass alone misses.

:func:`combine` gives ``confidence = mass * exp(-d / CONSISTENCY_PX)``. Heads without a
spatial distribution (``regress``) have mass 1.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["mass", "peak_mass", "window_mass", "shifted", "combine", "view_shift", "RADIUS_PX", "CONSISTENCY_PX"]

RADIUS_PX = 2.0
"""Radius (input pixels) around the estimate within which the soft-argmax weight counts as agreeing."""

CONSISTENCY_PX = 1.0
"""Disagreement between the two views (px) that divides the confidence by e."""


def peak_mass(out: dict, radius: float = RADIUS_PX) -> torch.Tensor:
    """``(N,)``: the soft-argmax weight whose located points lie within ``radius`` px of the estimate."""
    if "prob" not in out:
        return torch.ones(out["pixel"].shape[0], dtype=out["pixel"].dtype, device=out["pixel"].device)
    d2 = ((out["loc"] - out["pixel"].unsqueeze(1)) ** 2).sum(-1)  # (N, K)
    return (out["prob"] * (d2 <= radius * radius)).sum(-1).clamp(0.0, 1.0)


def window_mass(out: dict) -> torch.Tensor:
    """``(N,)``: the heatmap's softmax weight inside the window the estimate used (``model.window``)."""
    return (out["prob"] * out["near"]).sum(-1).clamp(0.0, 1.0)


def mass(out: dict) -> torch.Tensor:
    """:func:`window_mass` for a windowed heatmap head, else :func:`peak_mass`."""
    return window_mass(out) if "near" in out else peak_mass(out)


def view_shift(arch) -> int:
    """The second view's shift in pixels (both axes): half the stem's stride, at least 1."""
    return max(1, int(arch.stem_stride) // 2)


def shifted(images: np.ndarray, s: int) -> np.ndarray:
    """uint8 ``(N, H, W, 3)`` moved ``s`` px right and down (content at ``(u, v)`` now at ``(u + s, v + s)``).

    The ``s`` new rows and columns repeat the first ones (edge replication, as a camera
    panned by ``s`` pixels would show nearly the same ground there).
    """
    x = np.asarray(images)
    out = np.empty_like(x)
    out[:, s:, s:] = x[:, :-s, :-s]
    out[:, :s, s:] = x[:, :1, :-s]
    out[:, s:, :s] = x[:, :-s, :1]
    out[:, :s, :s] = x[:, :1, :1]
    return out


def combine(out: dict, out_shifted: dict, s: int) -> torch.Tensor:
    """``(N,)`` confidence ``mass * exp(-d / CONSISTENCY_PX)`` of the first view (module docstring)."""
    d = torch.linalg.norm(out["pixel"].double() - (out_shifted["pixel"].double() - s), dim=-1)
    return (mass(out).double() * torch.exp(-d / CONSISTENCY_PX)).clamp(0.0, 1.0)

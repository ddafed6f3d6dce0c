"""Per-image training losses of the heads (:data:`LOSSES`) and the heatmap's peaked target."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn

__all__ = ["LOSSES", "heatmap_target", "heatmap_ce"]


def _loss_distance(out: dict, target_px: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """Per image: Huber loss (1 px) on the Euclidean pixel error, robust early, quadratic near zero."""
    d = torch.sqrt(((out["pixel"].float() - target_px) ** 2).sum(dim=1) + 1e-8)
    return torch.where(d < 1.0, 0.5 * d**2, d - 0.5)


def _loss_cells(out: dict, target_px: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """Per image: the paper's training, cross-entropy of the road-cell class."""
    return nn.functional.cross_entropy(out["logits"].float(), cells.long(), reduction="none")


LOSSES: dict[str, Callable] = {"heatmap": _loss_distance, "regress": _loss_distance, "cells": _loss_cells}


def heatmap_target(target_px: torch.Tensor, centres: torch.Tensor, stride: float) -> torch.Tensor:
    """``(N, K)``: the true position's bilinear weights on the heatmap's ``K`` locations (a peaked target).

    The locations form a regular ``n x n`` grid with spacing ``stride`` from ``centres[0]``;
    a position between four locations gives each the bilinear weight of its distance, so
    the target's mean is the position itself (clamped to the grid at the border).
    """
    n = int(round(math.sqrt(centres.shape[0])))
    g = ((target_px - centres[0]) / stride).clamp(0, n - 1)  # (N, 2) fractional (column, row)
    lo = g.floor().clamp(max=n - 2 if n > 1 else 0)
    f = g - lo
    t = torch.zeros(target_px.shape[0], n * n, device=target_px.device, dtype=torch.float32)
    for dc, dr in ((0, 0), (1, 0), (0, 1), (1, 1)):
        col, row = (lo[:, 0] + dc).clamp(max=n - 1), (lo[:, 1] + dr).clamp(max=n - 1)
        wgt = (f[:, 0] if dc else 1 - f[:, 0]) * (f[:, 1] if dr else 1 - f[:, 1])
        t.scatter_add_(1, (row * n + col).long().unsqueeze(1), wgt.unsqueeze(1).float())
    return t


def heatmap_ce(out: dict, target_px: torch.Tensor, head) -> torch.Tensor:
    """Per image: cross-entropy of the heatmap's softmax against :func:`heatmap_target`."""
    t = heatmap_target(target_px, head.centres, head.stride)
    return -(t * torch.log_softmax(out["logits"].float(), dim=-1)).sum(-1)

"""How far to trust one estimate: a confidence in [0, 1] from the network's own outputs on several views.

The heatmap head's estimate is a soft-argmax, ``p_hat = sum_k w_k l_k`` over the feature
map's locations ``k`` (weights ``w = softmax(h)``, located points ``l_k = c_k + s o_k``).
Two signals, measured on fresh images (docs/perception.md, "Confidence"):

- **mass**: the heatmap weight that agrees with the estimate. For a windowed head
  (``model.window > 0``) :func:`window_mass`, the softmax weight inside the window the
  estimate used; otherwise :func:`peak_mass`, the weight whose located points lie within
  :data:`RADIUS_PX` of the estimate. A heatmap split between the vehicle and a red car or
  a bridge's edge has little weight near its estimate.
- **consistency**: the same network on other *views* of the image (:func:`views`: the
  image translated by half the stem stride right, down, and both, edges replicated, and
  mirrored left to right), each view's estimate mapped back to the image
  (:func:`unview`): ``d_v = |p_hat(x) - T_v^-1 p_hat(T_v x)|``. A translated image falls
  on other patches of the stride-4 grid, a mirrored one on mirrored patches, so a mistake
  that hangs on one alignment of the pixels -- a lane-mark dash taken for the white roof
  square, with all the heatmap's weight on it -- moves, while the vehicle stays where it
  is. This is what catches the *confident* gross errors the mass alone misses.

The views cost forward passes, so they are consulted only where the mass leaves doubt:
below the model's own ``view_below``, the :data:`VIEW_SHARE` quantile of its calibration
images' masses (``model.json`` ``confidence.view_below``, :func:`view_cut`), so they run on
about half of the images the model was made for, whatever its training made of the mass's
scale. :func:`confidence` is that rule: ``mass`` where ``mass >= view_below``, else
:func:`combine`. The decision is per image, so the result does not depend on the batch.

:func:`combine` gives ``confidence = mass * mean_v exp(-d_v / CONSISTENCY_PX)``: a view
that loses the vehicle on its own lowers the confidence by a quarter at most, while a
mistake of the first view that every view sees through lowers it to the mass times ~0.
Heads without a spatial distribution (``regress``) have mass 1. How the views, the
constants and the thresholds were chosen, with the measurements: docs/perception.md,
"Confidence" (its dated table).
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["mass", "peak_mass", "window_mass", "views", "translate", "view_images", "unview", "combine",
           "confidence", "view_cut", "RADIUS_PX", "CONSISTENCY_PX", "VIEW_BELOW_MASS", "VIEW_SHARE",
           "AUTO_REJECT_SHARE"]

RADIUS_PX = 2.0
"""Radius (input pixels) around the estimate within which the soft-argmax weight counts as agreeing."""

CONSISTENCY_PX = 2.0
"""Disagreement between a view and the image (px) that divides that view's agreement by e."""

AUTO_REJECT_SHARE = 0.0075
"""``perception.reject_below: auto`` (the default): the threshold is at least the confidence below
which this share of the model's calibration images falls (``percopt train`` measures it and keeps
it in ``model.json``; :func:`percopt_cli.perception.train.threshold_record` adds the error guard)."""

VIEW_SHARE = 0.5
"""The share of a model's calibration images whose mass is below its ``view_below``
(:func:`view_cut`): the views run on about this share of the images."""

VIEW_BELOW_MASS = 0.996
"""The cut of a model whose ``model.json`` has no ``confidence.view_below`` (an older model): the
rule it was calibrated under, so its confidence stays what it was."""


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


def views(arch) -> tuple[tuple[int, int, bool], ...]:
    """The second views ``(dx, dy, mirrored)``: translations by ``h`` = half the stem stride
    (at least 1) right, down and both, and the left-right mirror image."""
    h = max(1, int(arch.stem_stride) // 2)
    return ((h, 0, False), (0, h, False), (h, h, False), (0, 0, True))


def translate(images: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """uint8 ``(N, H, W, 3)`` with the content at ``(u, v)`` moved to ``(u + dx, v + dy)``, ``dx, dy >= 0``.

    The new rows and columns repeat the first ones (edge replication, as a camera panned
    by a few pixels would show nearly the same ground there).
    """
    x = np.asarray(images)
    out = np.empty(x.shape, x.dtype)
    _translate_into(out, x, dx, dy)
    return out


def _translate_into(out: np.ndarray, x: np.ndarray, dx: int, dy: int) -> None:
    """:func:`translate` of ``x`` written into ``out`` (block copies: five times faster than a gather)."""
    h, w = x.shape[1:3]
    out[:, dy:, dx:] = x[:, :h - dy, :w - dx]
    out[:, :dy, dx:] = x[:, :1, :w - dx]
    out[:, :, :dx] = out[:, :, dx:dx + 1]


def view_images(images: np.ndarray, spec) -> np.ndarray:
    """The views of ``spec`` stacked view-major: ``(len(spec) * N, H, W, 3)``, one forward pass for all."""
    x = np.asarray(images)
    n = x.shape[0]
    out = np.empty((len(spec) * n, *x.shape[1:]), x.dtype)
    for i, (dx, dy, mirrored) in enumerate(spec):
        view = out[i * n:(i + 1) * n]
        if dx or dy:
            _translate_into(view, x, dx, dy)
            if mirrored:
                view[:] = view[:, :, ::-1].copy()
        else:
            view[:] = x[:, :, ::-1] if mirrored else x
    return out


def unview(pixel: torch.Tensor, spec, width: int) -> torch.Tensor:
    """``(V, N, 2)``: each view's estimates ``(V * N, 2)`` mapped back to the original image's pixels."""
    p = pixel.double().reshape(len(spec), -1, 2).clone()
    for i, (dx, dy, mirrored) in enumerate(spec):
        if mirrored:  # u -> W - 1 - u (pixel centres are integers), undone before the translation
            p[i, :, 0] = (width - 1) - p[i, :, 0]
        p[i, :, 0] -= dx
        p[i, :, 1] -= dy
    return p


def combine(out: dict, back: torch.Tensor) -> torch.Tensor:
    """``(N,)`` confidence ``mass * mean_v exp(-d_v / CONSISTENCY_PX)`` of the image (module docstring).

    ``back`` ``(V, N, 2)``: the views' estimates in the image's pixels (:func:`unview`).
    """
    d = torch.linalg.norm(out["pixel"].double().unsqueeze(0) - back.to(out["pixel"].device), dim=-1)  # (V, N)
    return (mass(out).double() * torch.exp(-d / CONSISTENCY_PX).mean(0)).clamp(0.0, 1.0)


def view_cut(masses: np.ndarray, share: float = VIEW_SHARE) -> float:
    """A model's ``view_below``: the ``share`` (:data:`VIEW_SHARE`) quantile of its calibration images' masses.

    The order statistic at rank ``floor(share * n)`` (0-based) of the sorted masses, so the
    views run on the images below it: at most that share of the calibration set
    (``share >= 1``: every image, the cut is infinite).
    """
    m = np.sort(np.asarray(masses, dtype=np.float64).ravel())
    if m.size == 0:
        raise ValueError("view_cut needs at least one mass")
    return float("inf") if share >= 1 else float(m[min(m.size - 1, int(np.floor(share * m.size)))])


def confidence(out: dict, images: np.ndarray, forward, arch, view_below: float = VIEW_BELOW_MASS) -> torch.Tensor:
    """``(N,)`` confidence of the estimates ``out`` of ``images``: the mass, and :func:`combine` where it is doubtful.

    ``forward(images) -> dict`` is the network's forward pass; it runs on the views
    (:func:`view_images`) of the images whose mass is below ``view_below`` (the model's
    cut, :func:`view_cut`; above 1, every image), in passes of at most ``len(images)``
    images (the caller's batch: so the memory of a pass is what the caller planned for),
    and not at all when there are none.
    """
    m = mass(out).double()
    conf = m.clone()
    doubt = torch.nonzero(m < view_below).squeeze(1)
    if doubt.numel():
        spec = views(arch)
        v = view_images(images[doubt.cpu().numpy()], spec)
        step = images.shape[0]
        pixel = torch.cat([forward(v[i:i + step])["pixel"] for i in range(0, v.shape[0], step)])
        conf[doubt] = combine({k: t[doubt] for k, t in out.items()}, unview(pixel, spec, images.shape[2]))
    return conf

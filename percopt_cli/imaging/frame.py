"""The frame a block of images is drawn in, the effect interface, and how a pipeline's runs are drawn.

:class:`Frame` carries a block of images and its per-image draws through the pipeline;
:class:`Effect` is the interface every effect meets (paper.py, effects/); consecutive
*fused* effects are drawn by one call of :func:`percopt_cli.imaging.kernels.draw_fused`
(:func:`draw_fused`), consecutive photometric ones by one pass
(:func:`percopt_cli.imaging.effects.draw_photometric`), the others one by one (:func:`_runs`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from percopt_cli.imaging import effects as _fx

_KERNELS: Any = None


def _kernels() -> Any:
    """:mod:`percopt_cli.imaging.kernels`, imported on first use (it imports numba)."""
    global _KERNELS
    if _KERNELS is None:
        from percopt_cli.imaging import kernels

        _KERNELS = kernels
    return _KERNELS


@dataclass
class Frame:
    """One block of images being drawn; effects read and modify it in place.

    Attributes
    ----------
    images : (n, H, W, 3) uint8, a view of the output.
    pixels : (n, 2) continuous pixel position (u, v) of the vehicle centre.
    theta : (n,) heading, radians.
    draws : uniforms in [0, 1) per effect name, ``(n, k)``; absent for clean images.
    gain, offset : (n,) contrast gain and brightness offset (grey levels) the background used.
    level : (n,) index of the pre-jittered background.
    """

    images: np.ndarray
    pixels: np.ndarray
    theta: np.ndarray
    draws: dict[str, np.ndarray] | None
    gain: np.ndarray = field(default=None)  # type: ignore[assignment]
    offset: np.ndarray = field(default=None)  # type: ignore[assignment]
    level: np.ndarray = field(default=None)  # type: ignore[assignment]

    @property
    def clean(self) -> bool:
        return self.draws is None

    @property
    def n(self) -> int:
        return int(self.images.shape[0])


class Effect:
    """An image effect: ``draws`` uniforms per image, ``apply(frame)`` in place.

    A *fused* effect is drawn by :func:`percopt_cli.imaging.kernels.draw_fused`: ``prepare(frame)``
    computes the block's per-image parameters (vectorized numpy, no pixels touched) as the
    kernel's arguments for the effect's ``slot``, and the renderer draws a run of
    consecutive fused effects with one kernel call, image by image, so each image is built
    in the cache and written once. ``apply`` draws the effect alone the same way.
    A *photometric* effect (``photo_slot``: shadows, white balance, noise, sensor noise)
    is drawn likewise by :func:`percopt_cli.imaging.effects.draw_photometric` (:func:`_runs`).
    """

    name: ClassVar[str] = ""
    draws: int = 0
    randomizes: bool = True  # skipped on clean images (rng=None)
    slot: ClassVar[str | None] = None  # fused effects: 'bg', 'discs', 'vehicle' or 'noise'

    def apply(self, frame: Frame) -> None:
        if self.slot is None:  # pragma: no cover - interface
            raise NotImplementedError
        draw_fused(frame, [self])

    def prepare(self, frame: Frame) -> dict[str, Any]:  # pragma: no cover - interface
        raise NotImplementedError


#: kernel argument order of :func:`percopt_cli.imaging.kernels.draw_fused`, by slot (fixed drawing order)
_SLOTS: dict[str, tuple[str, ...]] = {
    "bg": ("bank", "level"),
    "discs": ("d_u", "d_k", "d_palette", "d_gain", "d_offset", "d_pixels", "d_keepout", "d_rmin", "d_rmax",
              "d_margin", "dist", "half"),
    "vehicle": ("table", "base", "du", "dv", "wu", "wv", "row0", "col0", "colour"),
    "noise": ("noise_bank", "noise_off"),
}
_I, _F = np.zeros(1, np.int64), np.zeros(1, np.float32)
_ABSENT: dict[str, Any] = {
    "bank": np.zeros((1, 1), np.uint8), "level": _I,
    "d_u": np.zeros((1, 1)), "d_k": 0, "d_palette": np.zeros((1, 3)), "d_gain": np.zeros(1), "d_offset": np.zeros(1),
    "d_pixels": np.zeros((1, 2)), "d_keepout": 0.0, "d_rmin": 0.0, "d_rmax": 0.0, "d_margin": 0.0,
    "dist": np.zeros((1, 1), np.float32), "half": 0,
    "table": np.zeros((1, 1), np.float32), "base": _I, "du": 0, "dv": 0, "wu": _F, "wv": _F,
    "row0": _I, "col0": _I, "colour": np.zeros((1, 3), np.float32),
    "noise_bank": np.zeros(1, np.uint8), "noise_off": _I,
}


def _slot(eff: Any) -> str | None:
    """The fused-kernel slot of an effect (None: it draws itself; effects.py's effects have none)."""
    return getattr(eff, "slot", None)


def draw_fused(frame: Frame, run: list[Effect]) -> None:
    """Draw consecutive fused effects (slots in :data:`_SLOTS` order) on a frame with one kernel call."""
    order = list(_SLOTS)
    args: list[Any] = []
    given = {eff.slot: eff.prepare(frame) for eff in run}
    if [order.index(s) for s in given] != sorted(order.index(s) for s in given):  # pragma: no cover
        raise AssertionError(f"fused effects out of order: {list(given)}")
    for slot, names in _SLOTS.items():
        prep = given.get(slot)
        args.append(prep is not None)
        args.extend(prep[k] if prep is not None else _ABSENT[k] for k in names)
    scratch = np.empty(frame.images.shape[1:], np.uint8)
    _kernels().draw_fused(frame.images, scratch, *args)


def _runs(effects: list[Effect]) -> list[tuple[str, list[Effect]]]:
    """The pipeline cut into runs drawn by one call each: ``(kind, effects)``.

    ``kind`` is ``"fused"`` (consecutive effects with a :data:`_SLOTS` slot: one
    :func:`draw_fused` call), ``"photo"`` (consecutive per-pixel photometric effects: one
    :func:`percopt_cli.imaging.effects.draw_photometric` call) or ``"apply"`` (one effect drawing
    itself). An effect with both slots (``noise``) joins the run it follows; at the start
    of a run it is photometric if the next effect is only photometric.
    """
    runs: list[tuple[str, list[Effect]]] = []
    i = 0
    while i < len(effects):
        e, nxt = effects[i], effects[i + 1] if i + 1 < len(effects) else None
        if _slot(e) is not None and not (_fx.photo_slot(e) is not None and nxt is not None
                                         and _fx.photo_slot(nxt) is not None and _slot(nxt) is None):
            kind, member = "fused", _slot
        elif _fx.photo_slot(e) is not None:
            kind, member = "photo", _fx.photo_slot
        else:
            kind, member = "apply", None
        j = i + 1
        if member is not None:
            while j < len(effects) and member(effects[j]) is not None:
                j += 1
        runs.append((kind, effects[i:j]))
        i = j
    return runs


def _draw_run(frame: Frame, kind: str, run: list[Effect]) -> None:
    """Draw one run of :func:`_runs` on a frame."""
    if kind == "fused":
        draw_fused(frame, run)
    elif kind == "photo":
        _fx.draw_photometric(frame, run)
    else:
        run[0].apply(frame)

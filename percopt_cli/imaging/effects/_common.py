"""What the effects share: the kernels' module, the blend :func:`stamp`, coverage helpers, the base :class:`_Fx`."""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from percopt_cli.imaging.effects.presets import DEFAULTS


def _kernels():
    """:mod:`percopt_cli.imaging.fx_kernels`, imported on first use (numba is not loaded for config-only commands)."""
    from percopt_cli.imaging import fx_kernels

    return fx_kernels


def _c_flat(images: np.ndarray) -> np.ndarray:
    """``images (n, ...)`` as a C-contiguous ``(n, B)`` view (the kernels write through it)."""
    if not images.flags.c_contiguous:
        raise ValueError("images must be C-contiguous")
    return images.reshape(images.shape[0], -1)


#: argument order of :func:`percopt_cli.imaging.fx_kernels.photometric`, by photometric slot (fixed order:
#: the pipeline order of :data:`ORDER`; ``noise`` is render.py's paper noise). An absent slot's first


def _jitter(colour: np.ndarray, gain: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Contrast ``gain`` around mid-grey and brightness ``offset``, as the background's."""
    return gain * (colour - 128.0) + 128.0 + offset


def _shift_patches(alpha: np.ndarray, dr: np.ndarray, dc: np.ndarray) -> np.ndarray:
    """Patches ``(m, P, P, ...)`` re-read from an origin moved by ``(dr, dc)`` (zeros outside)."""
    m, p = alpha.shape[:2]
    padded = np.zeros((m, 3 * p, 3 * p) + alpha.shape[3:], alpha.dtype)
    padded[:, p:2 * p, p:2 * p] = alpha
    k = np.arange(p)
    rows = np.clip(p + dr[:, None] + k[None, :], 0, 3 * p - 1)
    cols = np.clip(p + dc[:, None] + k[None, :], 0, 3 * p - 1)
    return padded[np.arange(m)[:, None, None], rows[:, :, None], cols[:, None, :]]


def stamp(images: np.ndarray, img: np.ndarray, row0: np.ndarray, col0: np.ndarray, alpha: np.ndarray,
          colour: np.ndarray, extra: np.ndarray | None = None, lo: float = 0.0, hi: float = 255.0) -> None:
    """Blend square patches into images in place: ``x <- x + alpha (colour - x) + extra``.

    Parameters
    ----------
    images : (n, H, W, 3) uint8, C-contiguous.
    img : (m,) image of each patch; row0, col0 : (m,) its top-left pixel (parts outside
        the image are dropped; ``P <= min(H, W)``).
    alpha : (m, P, P) coverage in [0, 1]; colour : (m, 3) or (m, P, P, 3).
    extra : optional (m, P, P, 3) term added after the blend (a second layer already
        multiplied by its coverage); the result is clipped to ``[lo, hi]`` and rounded.
    """
    n, h, w, _ = images.shape
    p = alpha.shape[1]
    if img.size == 0:
        return
    r0 = np.clip(row0, 0, h - p)
    c0 = np.clip(col0, 0, w - p)
    moved = (r0 != row0) | (c0 != col0)
    colour = np.asarray(colour, np.float32)
    if moved.any():
        dr, dc = (r0 - row0)[moved], (c0 - col0)[moved]
        alpha = alpha.copy()
        alpha[moved] = _shift_patches(alpha[moved], dr, dc)
        if colour.ndim == 4:
            colour = colour.copy()
            colour[moved] = _shift_patches(colour[moved], dr, dc)
        if extra is not None:
            extra = extra.copy()
            extra[moved] = _shift_patches(extra[moved], dr, dc)
    s0, s1, s2, s3 = images.strides
    win = np.lib.stride_tricks.as_strided(images, shape=(n, h, w - p + 1, p, 3), strides=(s0, s1, s2, s2, s3))
    rows = r0[:, None] + np.arange(p)[None, :]
    key = (img[:, None], rows, c0[:, None])
    x = win[key].astype(np.float32)  # (m, P, P, 3)
    c = colour[:, None, None, :] if colour.ndim == 2 else colour
    x += alpha[..., None] * (c - x)
    if extra is not None:
        x += extra
    np.clip(x, lo, hi, out=x)
    x += 0.5
    win[key] = x.astype(np.uint8)


def _grid(p: int, ss: int) -> tuple[np.ndarray, np.ndarray]:
    """Supersample offsets ``(p*ss, p*ss)`` (u right, v down) from the centre of a ``p x p`` patch."""
    o = (np.arange(ss) + 0.5) / ss - 0.5
    g = (np.arange(p)[:, None] + o[None, :]).ravel() - (p - 1) / 2
    return np.meshgrid(g, g)


def _box(p: int, length: float, width: float, angle: float, ss: int = 6, du: float = 0.0, dv: float = 0.0) -> np.ndarray:
    """Coverage ``(p, p)`` of a rectangle (long side ``length`` at ``angle`` from +u, counter-clockwise
    as seen on the map) centred at ``(du, dv)`` from the patch centre."""
    uu, vv = _grid(p, ss)
    uu, vv = uu - du, vv - dv
    c, s = math.cos(angle), math.sin(angle)
    x = c * uu - s * vv  # the map's y is -v
    y = -s * uu - c * vv
    inside = (np.abs(x) <= length / 2) & (np.abs(y) <= width / 2)
    return inside.reshape(p, ss, p, ss).mean(axis=(1, 3)).astype(np.float32)


def _disc(p: int, radius: float, ss: int = 6, du: float = 0.0, dv: float = 0.0) -> np.ndarray:
    uu, vv = _grid(p, ss)
    inside = np.hypot(uu - du, vv - dv) <= radius
    return inside.reshape(p, ss, p, ss).mean(axis=(1, 3)).astype(np.float32)


class _Fx:
    """Base of this module's effects (the Effect interface of render.py, duck-typed).

    ``draws`` uniforms per image, ``apply(frame)`` in place; ``randomizes`` effects are
    skipped for clean images (``render(states, rng=None)``).
    """

    name: ClassVar[str] = ""
    draws: int = 0
    randomizes: bool = True

    def __init__(self, r, cfg) -> None:
        self.r = r
        params = getattr(r, "effect_params", None) or {}
        self.p = params.get(self.name) or dict(DEFAULTS.get(self.name, {}))

    def apply(self, frame) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def _lohi(self) -> tuple[int, int]:
        m = int(getattr(self.r, "margin", 0))
        return m, 255 - m

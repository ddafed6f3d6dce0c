"""``white_balance``: exposure and white-balance shifts per image."""

from __future__ import annotations

from typing import Any

import numpy as np

from percopt_cli.imaging.effects._common import _Fx, _kernels
from percopt_cli.imaging.effects.photometric import draw_photometric, photometric


def white_balance(images: np.ndarray, gains: np.ndarray, lo: int = 0, hi: int = 255) -> None:
    """Per-image, per-channel gains ``x <- clip(round(g_c x), lo, hi)`` in place (one lookup table per image).

    The gain is rounded to float32 and the product ``f32(x) g`` rounded half to even, as
    the per-image lookup table this replaced (``cv2.LUT``) did; one compiled pass over the
    block (the white-balance stage of :func:`percopt_cli.imaging.fx_kernels.photometric`).

    Parameters
    ----------
    images : (n, H, W, 3) uint8, C-contiguous; gains : (n, 3) exposure x white-balance gains.
    """
    photometric(images, {"white_balance": {"gains": np.ascontiguousarray(gains, dtype=np.float32),
                                           "wb_lo": np.float32(lo), "wb_hi": np.float32(hi)}})


class WhiteBalance(_Fx):
    """Exposure (+-``exposure`` stops) and red/blue gains (+-``balance``) per image."""

    name = "white_balance"
    draws = 3
    photo_slot = "white_balance"

    def __init__(self, r, cfg) -> None:
        super().__init__(r, cfg)
        _kernels()  # numba and the kernels loaded with the renderer, not at the first image

    def prepare(self, frame) -> dict[str, Any]:
        """The white-balance stage's arguments of :func:`photometric`: per-image channel gains (float32)."""
        u = frame.draws[self.name]
        e = 2.0 ** (self.p["exposure"] * (2 * u[:, 0] - 1))
        b = self.p["balance"]
        gains = np.stack([e * (1 + b * (2 * u[:, 1] - 1)), e, e * (1 + b * (2 * u[:, 2] - 1))], axis=-1)
        lo, hi = self._lohi()
        return {"gains": gains.astype(np.float32), "wb_lo": np.float32(lo), "wb_hi": np.float32(hi)}

    def apply(self, frame) -> None:
        draw_photometric(frame, [self])

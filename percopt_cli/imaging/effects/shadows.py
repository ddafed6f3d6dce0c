"""``shadows``: long cast shadows of a low sun."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from percopt_cli.imaging.effects._common import _Fx, _kernels
from percopt_cli.imaging.effects.photometric import draw_photometric, photometric


def apply_shadows(images: np.ndarray, masks: np.ndarray, lo: int = 0) -> None:
    """Darken images in place by multiplicative masks: ``x <- max(round(x m / 255), lo)``.

    ``round(x m / 255)`` is OpenCV's ``multiply(scale=1/255)`` on uint8 (``x m`` is exact in
    float32 and never a half away from a multiple of 255; the shadows stage of
    :func:`percopt_cli.imaging.fx_kernels.photometric`).

    Parameters
    ----------
    images : (n, H, W, 3) uint8, C-contiguous; masks : (n, H, W, 3) uint8, 255 meaning no shade.
    """
    n = images.shape[0]
    if n == 0:
        return
    m = np.ascontiguousarray(masks, dtype=np.uint8).reshape(n, -1)
    photometric(images, {"shadows": {"masks": m, "sh_k": np.arange(n, dtype=np.int64), "sh_identity": -1,
                                     "sh_lo": np.float32(lo)}})


class Shadows(_Fx):
    """Long cast shadows of a low sun: one of 32 masks drawn once per scene, per shaded image.

    Each mask holds the shadows of eight to fourteen casters (trees and buildings, many
    outside the view) swept along one sun azimuth by about ``length_px``; the soft edge is
    a penumbra of about a pixel. Inside a shadow the image is darkened by ``strength``.
    """

    name = "shadows"
    draws = 2
    BANK = 32
    photo_slot = "shadows"

    def __init__(self, r, cfg) -> None:
        super().__init__(r, cfg)
        import cv2

        size = r.camera.size
        rng = np.random.default_rng(np.random.SeedSequence([r.config.texture_seed, 31]))
        ss = 2
        o = (np.arange(ss) + 0.5) / ss - 0.5
        g = (np.arange(size)[:, None] + o[None, :]).ravel()
        uu, vv = np.meshgrid(g, g)
        masks = np.full((self.BANK + 1, size, size, 3), 255, np.uint8)  # the last: no shade
        length = float(self.p["length_px"])
        for b in range(self.BANK):
            az = rng.uniform(0, 2 * math.pi)
            d = np.array([math.cos(az), math.sin(az)])
            shade = np.zeros(uu.shape, bool)
            for _ in range(int(rng.integers(8, 15))):
                c0 = rng.uniform(-0.2 * size, 1.2 * size, 2)
                rad = rng.uniform(0.03, 0.09) * size
                ln = length * rng.uniform(0.6, 1.4)
                # only the samples of the caster's bounding box (one pixel of margin): outside it
                # every distance exceeds rad, and inside it the formula is the same, so the bits are
                u0, u1 = np.searchsorted(g, [min(c0[0], c0[0] + ln * d[0]) - rad - 1, max(c0[0], c0[0] + ln * d[0]) + rad + 1])
                v0, v1 = np.searchsorted(g, [min(c0[1], c0[1] + ln * d[1]) - rad - 1, max(c0[1], c0[1] + ln * d[1]) + rad + 1])
                rel_u, rel_v = uu[v0:v1, u0:u1] - c0[0], vv[v0:v1, u0:u1] - c0[1]
                t = np.clip(rel_u * d[0] + rel_v * d[1], 0.0, ln)
                dist = np.hypot(rel_u - t * d[0], rel_v - t * d[1])
                shade[v0:v1, u0:u1] |= dist <= rad
            cov = shade.reshape(size, ss, size, ss).mean(axis=(1, 3)).astype(np.float32)
            cov = cv2.GaussianBlur(cov, (0, 0), 0.6)
            masks[b] = np.rint(255.0 * (1.0 - float(self.p["strength"]) * cov)).astype(np.uint8)[..., None]
        self.masks = masks
        self._flat_masks = masks.reshape(self.BANK + 1, -1)
        _kernels()  # numba and the kernels loaded with the renderer, not at the first image

    def prepare(self, frame) -> dict[str, Any]:
        """The shadows stage's arguments of :func:`photometric`: which mask each image takes."""
        u = frame.draws[self.name]
        k = np.minimum((u[:, 1] * self.BANK).astype(np.int64), self.BANK - 1)
        k[u[:, 0] >= self.p["probability"]] = self.BANK  # the identity mask: x * 255 / 255 = x exactly
        return {"masks": self._flat_masks, "sh_k": k, "sh_identity": self.BANK, "sh_lo": np.float32(self._lohi()[0])}

    def apply(self, frame) -> None:
        draw_photometric(frame, [self])

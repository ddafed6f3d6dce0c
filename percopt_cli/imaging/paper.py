"""The ``paper`` preset's effects: background, distractors, vehicle, blur, noise (render.py's pipeline).

Each effect is built with its renderer ``r`` (a :class:`~percopt_cli.imaging.render.Renderer`,
not imported here: render.py imports this module). Each fused effect computes its
per-image parameters with vectorized numpy (``prepare``) for
:func:`percopt_cli.imaging.frame.draw_fused`; blur draws itself. The scene palette and the
table sizes live here too (render.py re-exports them).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from percopt_cli.core.config import RandomizeConfig
from percopt_cli.imaging.frame import Effect, Frame

LEVELS = 15  # brightness and contrast levels each (odd, so unit gain / zero offset is one of them)
OFFSET_BINS = 16  # sub-pixel offsets of the vehicle coverage table, per axis
ANGLE_BINS = 32  # headings of the vehicle coverage table per quarter turn
NOISE_BANK_BYTES = 1 << 20
BLOCK_BYTES = 8 << 20  # images prepared together (fewer numpy calls per image)
BANK_BYTES_MAX = 48 << 20  # memory for the pre-jittered backgrounds

# Scene palette (RGB). Every colour has redness R - (G + B)/2 = -12 (distractors: <= -12),
# a quantity that is linear in the colour, preserved by luminance grain and brightness
# offsets and scaled by contrast; so every mixture of them is equally "not red" and the
# redness of a pixel measures the vehicle's coverage (see :func:`redness_centroid`).
BASE_REDNESS = -12.0
GRASS = np.array([78.0, 122.0, 58.0])
ISLAND = np.array([70.0, 124.0, 40.0])
ASPHALT = np.array([88.0, 94.0, 106.0])
MARK = np.array([214.0, 226.0, 226.0])
KERB = np.array([170.0, 180.0, 184.0])
PARKED = np.array([56.0, 64.0, 72.0])
DISTRACTOR_COLOURS = np.array(
    [[220, 232, 232], [40, 80, 200], [50, 190, 210], [30, 40, 44], [136, 146, 150], [110, 200, 60]],
    dtype=np.float64,
)


def _noise_margin(sigma: float) -> int:
    """Largest absolute noise value: samples are clipped to +-3.5 sigma."""
    return int(math.ceil(3.5 * sigma)) if sigma > 0 else 0


def _jitter(values: np.ndarray, gain: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Contrast ``gain`` around mid-grey and brightness ``offset`` (grey levels)."""
    return gain * (values - 128.0) + 128.0 + offset


def _smooth_noise(rng: np.random.Generator, size: int, scale: float) -> np.ndarray:
    """Zero-mean unit-std low-frequency noise ``(size, size)`` (Gaussian-filtered white noise)."""
    import cv2

    white = rng.standard_normal((size, size)).astype(np.float32)
    if scale > 0:
        white = cv2.GaussianBlur(white, (0, 0), sigmaX=scale, borderType=cv2.BORDER_REFLECT_101)
    white -= white.mean()
    std = float(white.std())
    return white / std if std > 0 else white


class Background(Effect):
    """Copy a pre-jittered background: brightness offset and contrast gain per image."""

    name = "background"
    randomizes = False
    slot = "bg"

    def __init__(self, r: Any, cfg: RandomizeConfig) -> None:
        self.r = r
        self.draws = 2 if (cfg.brightness > 0 or cfg.contrast > 0) else 0
        steps = np.linspace(-1.0, 1.0, LEVELS)
        self.n_levels = LEVELS
        gains = 1.0 + cfg.contrast * steps
        offsets = 255.0 * cfg.brightness * steps
        self.gains, self.offsets = np.meshgrid(gains, offsets, indexing="ij")
        self.gains, self.offsets = self.gains.ravel(), self.offsets.ravel()
        m = r.margin
        bg = r.background.astype(np.float32)
        self.bank = np.empty((LEVELS * LEVELS,) + bg.shape, np.uint8)
        for i, (g, o) in enumerate(zip(self.gains, self.offsets, strict=True)):
            self.bank[i] = np.clip(np.rint(_jitter(bg, g, o)), m, 255 - m)
        self.identity = (LEVELS // 2) * LEVELS + LEVELS // 2
        self.rows = self.bank.reshape(LEVELS * LEVELS, -1)
        self.clean_rows = r.background.reshape(1, -1)

    def prepare(self, frame: Frame) -> dict[str, Any]:
        if frame.clean:
            frame.level = np.full(frame.n, -1)
            frame.gain, frame.offset = np.ones(frame.n), np.zeros(frame.n)
            return {"bank": self.clean_rows, "level": np.zeros(frame.n, np.int64)}
        if self.draws:
            u = frame.draws[self.name]
            q = np.minimum((u * LEVELS).astype(np.int64), LEVELS - 1)
            level = q[:, 0] * LEVELS + q[:, 1]
        else:
            level = np.full(frame.n, self.identity)
        frame.gain, frame.offset = self.gains[level], self.offsets[level]
        frame.level = level
        return {"bank": self.rows, "level": level}


class Distractors(Effect):
    """Up to ``k`` non-red blobs (discs of 1 to 2.5 px radius) per image, away from the vehicle."""

    name = "distractors"
    R_MIN, R_MAX = 1.0, 2.5
    slot = "discs"

    def __init__(self, r: Any, cfg: RandomizeConfig) -> None:
        self.r = r
        self.k = cfg.distractors
        self.draws = 1 + 4 * self.k  # count, then per blob: u, v, radius, colour
        self.half = int(math.ceil(self.R_MAX + 0.5))
        k = np.arange(2 * self.half + 1) - self.half
        self.dist = np.hypot(k[:, None], k[None, :]).astype(np.float32)  # (P, P) from the patch centre
        self.keepout = r.vehicle_reach + self.R_MAX + 1.0

    def prepare(self, frame: Frame) -> dict[str, Any]:
        """The kernel's arguments; it turns each image's uniforms into blobs (:func:`kernels._blobs`).

        Per image: ``count = min(floor(u0 (k + 1)), k)`` blobs; blob ``j`` from ``u[1 + 4 j:
        5 + 4 j] = (du, dv, dr, dc)``: centre pixel ``(floor(dv H), floor(du W))``, drawn only
        if farther than ``keepout`` px from the vehicle centre, radius ``R_MIN + (R_MAX -
        R_MIN) dr`` (float32), colour ``DISTRACTOR_COLOURS[floor(6 dc)]`` with the image's
        contrast and brightness, clipped to ``[m, 255 - m]``, float32.
        """
        return {"d_u": np.ascontiguousarray(frame.draws[self.name]), "d_k": self.k,
                "d_palette": DISTRACTOR_COLOURS, "d_gain": frame.gain, "d_offset": frame.offset,
                "d_pixels": np.ascontiguousarray(frame.pixels, dtype=np.float64),
                "d_keepout": float(self.keepout), "d_rmin": self.R_MIN, "d_rmax": self.R_MAX,
                "d_margin": float(self.r.margin), "dist": self.dist, "half": self.half}


class Vehicle(Effect):
    """The red square of side ``render.vehicle_size`` rotated by the heading, tent-filtered coverage."""

    name = "vehicle"
    randomizes = False
    slot = "vehicle"

    def __init__(self, r: Any, cfg: RandomizeConfig) -> None:
        self.r = r
        self.colour = np.asarray(r.config.vehicle_color, dtype=np.float64)

    def prepare(self, frame: Frame) -> dict[str, Any]:
        r = self.r
        base, wu, wv, row0, col0, du, dv = r._coverage_lookup(frame.pixels, frame.theta)
        n = base.shape[0]
        if frame.clean:
            colour = np.broadcast_to(self.colour, (n, 3))
        else:
            colour = np.clip(_jitter(self.colour, frame.gain[:, None], frame.offset[:, None]), r.margin, 255 - r.margin)
        return {"table": r._table, "base": base, "du": du, "dv": dv, "wu": wu, "wv": wv, "row0": row0,
                "col0": col0, "colour": np.ascontiguousarray(colour, dtype=np.float32)}


class Blur(Effect):
    """Gaussian blur of sigma ``render.randomize.blur`` pixels, all images at once (separable, OpenCV)."""

    name = "blur"

    def __init__(self, r: Any, cfg: RandomizeConfig) -> None:
        import cv2

        self.sigma = cfg.blur
        radius = max(1, int(math.ceil(3 * self.sigma)))
        self.k = cv2.getGaussianKernel(2 * radius + 1, self.sigma).astype(np.float32).ravel()

    def apply(self, frame: Frame) -> None:
        import cv2

        x = frame.images
        n, h, w, _ = x.shape
        one = np.ones(1, np.float32)
        # Rows of all images side by side as one 3-channel image (n*H, W), then columns
        # as (H, n*W): each pass filters within one image, borders reflected per image.
        rows = cv2.sepFilter2D(x.reshape(n * h, w, 3), -1, self.k, one, borderType=cv2.BORDER_REFLECT_101)
        cols = np.ascontiguousarray(rows.reshape(n, h, w, 3).transpose(1, 0, 2, 3)).reshape(h, n * w, 3)
        cols = cv2.sepFilter2D(cols, -1, one, self.k, borderType=cv2.BORDER_REFLECT_101)
        x[...] = cols.reshape(h, n, w, 3).transpose(1, 0, 2, 3)


class Noise(Effect):
    """Additive Gaussian sensor noise of std ``render.randomize.noise`` grey levels (bank + random offset).

    Both a fused paper effect (slot ``noise`` of :func:`draw_fused`: after the vehicle, as
    in ``paper``) and a photometric one (slot ``noise`` of :func:`percopt_cli.imaging.effects.photometric`:
    between white balance and sensor noise, as in ``realistic``), with the same arguments
    and the same bytes; ``apply`` draws it with :func:`draw_fused`.
    """

    name = "noise"
    draws = 1
    slot = "noise"
    photo_slot = "noise"

    def __init__(self, r: Any, cfg: RandomizeConfig) -> None:
        self.r = r
        self.nbytes = r.image_bytes
        size = max(NOISE_BANK_BYTES, 4 * self.nbytes)
        rng = np.random.default_rng(np.random.SeedSequence([r.config.texture_seed, 1]))
        m = r.margin
        noise = np.clip(np.rint(rng.standard_normal(size, dtype=np.float32) * cfg.noise), -m, m)
        self.bank = noise.astype(np.int8).view(np.uint8)  # two's complement: uint8 addition wraps exactly
        self.span = size - self.nbytes + 1

    def prepare(self, frame: Frame) -> dict[str, Any]:
        return {"noise_bank": self.bank, "noise_off": (frame.draws[self.name][:, 0] * self.span).astype(np.int64)}

"""``sensor_noise``: signal-dependent (shot + read) noise, saturating."""

from __future__ import annotations

from typing import Any

import numpy as np

from percopt_cli.imaging.effects._common import _c_flat, _Fx, _kernels
from percopt_cli.imaging.effects.photometric import draw_photometric


def sensor_noise(images: np.ndarray, z16: np.ndarray, read: float, shot: float) -> None:
    """Signal-dependent noise in place: ``x <- clip(x + round(sigma(x) z), 0, 255)``, ``sigma^2 = read^2 + shot x``.

    The variance ``read^2 + shot x`` is the usual Poisson-Gaussian model of a photodiode
    (shot noise proportional to the signal, read noise constant). ``z16 (n, H, W, 3)``
    int16 are standard normal samples times 16 (|z| <= 4); see :func:`sensor_noise_split`,
    which this calls with ``z16`` split into its positive and negative parts.
    """
    z = np.asarray(z16)
    sensor_noise_split(images, np.clip(z, 0, 255).astype(np.uint8), np.clip(-z, 0, 255).astype(np.uint8), read, shot)


def sensor_noise_split(images: np.ndarray, zpos: np.ndarray, zneg: np.ndarray, read: float, shot: float) -> None:
    """:func:`sensor_noise` with ``16 z`` given as ``zpos = max(16 z, 0)``, ``zneg = max(-16 z, 0)`` (uint8).

    ``sigma`` is tabulated per grey level in 1/16 grey levels, so ``|sigma z| = (16
    sigma)(16 |z|) / 256``; then ``x <- (x + round(sigma zpos)) - round(sigma zneg)`` with
    saturating uint8 arithmetic and rounding half to even (only one of the two parts is
    non-zero per sample, so this is exactly ``clip(x + round(sigma z), 0, 255)``): one
    compiled pass (:func:`percopt_cli.imaging.fx_kernels.sensor_noise`), the same bytes as the five
    OpenCV uint8 passes it replaced.
    """
    n = images.shape[0]
    if n == 0:
        return
    nb = images[0].size
    pos = np.ascontiguousarray(zpos, dtype=np.uint8).reshape(-1)
    neg = np.ascontiguousarray(zneg, dtype=np.uint8).reshape(-1)
    _noise_kernel(read, shot)(_c_flat(images), pos, neg, np.arange(n, dtype=np.int64) * nb)


def _noise_kernel(read: float, shot: float):
    """The compiled sensor-noise pass for ``(read, shot)``: ``f(images (n, B), pos, neg, offset)``.

    ``16 sigma(x)``, rounded and clipped to [0, 255], is a table over the 256 grey levels
    (float64, as before the kernels). The kernel computes it per sample in float32
    (``rint(sqrt(256 read^2 + 256 shot x))``, vectorized), which is used only where it
    equals the table at every grey level (checked here, in numpy's float32: the same IEEE
    operations); otherwise the table itself is read per sample (slower, the same bytes).
    """
    k = _kernels()
    fast = _noise_fast(read, shot)
    if fast is not None:
        return lambda images, pos, neg, off: k.sensor_noise(images, pos, neg, off, *fast)
    lut = _sigma_table(read, shot)
    return lambda images, pos, neg, off: k.sensor_noise_lut(images, pos, neg, off, lut)


def _sigma_table(read: float, shot: float) -> np.ndarray:
    """``16 sigma(x)`` per grey level, rounded and clipped to [0, 255] (float64 arithmetic), ``(256,)`` float32."""
    sigma = np.sqrt(read * read + shot * np.arange(256, dtype=np.float64))
    return np.clip(np.rint(16.0 * sigma), 0, 255).astype(np.float32)


def _noise_fast(read: float, shot: float) -> tuple[np.float32, np.float32] | None:
    """``(256 read^2, 256 shot)`` in float32 if ``min(rint(sqrt(a2 + b x)), 255)`` is the table at every x, else None."""
    a2, b = np.float32(256.0 * read * read), np.float32(256.0 * shot)
    fast = np.minimum(np.rint(np.sqrt(a2 + b * np.arange(256, dtype=np.float32))), np.float32(255.0))
    return (a2, b) if np.array_equal(fast, _sigma_table(read, shot)) else None


class SensorNoise(_Fx):
    """Poisson-Gaussian sensor noise (``read``, ``shot``) from a bank of normals at a random offset per image.

    The noise saturates at 0 and 255 (as a sensor does), unlike the paper's noise."""

    name = "sensor_noise"
    draws = 1
    photo_slot = "sensor_noise"

    def __init__(self, r, cfg) -> None:
        super().__init__(r, cfg)
        rng = np.random.default_rng(np.random.SeedSequence([r.config.texture_seed, 41]))
        self.nbytes = int(np.prod(r.image_shape))
        size = max(1 << 21, 4 * self.nbytes)
        z16 = np.rint(16.0 * np.clip(rng.standard_normal(size), -4, 4)).astype(np.int16)
        # the bank split into its positive and negative parts (the numpy reference's form, tests/fx_reference.py)
        self.pos = np.maximum(z16, 0).astype(np.uint8)
        self.neg = np.maximum(-z16, 0).astype(np.uint8)
        self.win_pos = np.lib.stride_tricks.sliding_window_view(self.pos, self.nbytes)
        self.win_neg = np.lib.stride_tricks.sliding_window_view(self.neg, self.nbytes)
        self.span = size - self.nbytes + 1
        self.z8 = z16.astype(np.int8)  # |16 z| <= 64: the bank as one signed stream for the kernel
        read, shot = float(self.p["read"]), float(self.p["shot"])
        _kernels()  # numba and the kernels loaded with the renderer, not at the first image
        fast = _noise_fast(read, shot)
        # the float32 sigma formula where it is the float64 table at every grey level, else the table
        self._sigma = {"sn_a2": fast[0] if fast else np.float32(0), "sn_b": fast[1] if fast else np.float32(0),
                       "sn_lut": _sigma_table(read, shot), "sn_table": fast is None}

    def prepare(self, frame) -> dict[str, Any]:
        """The sensor-noise stage's arguments of :func:`photometric`: each image's window of the bank."""
        off = (frame.draws[self.name][:, 0] * self.span).astype(np.int64)
        return {"z8": self.z8, "sn_off": off, **self._sigma}

    def apply(self, frame) -> None:
        draw_photometric(frame, [self])

"""JPEG's lossy path per image, by OpenCV (libjpeg-turbo): what a camera's compressed stream does to an image.

:func:`jpeg_roundtrip` returns, for each RGB image, ``cv2.imdecode(cv2.imencode(".jpg", image,
[IMWRITE_JPEG_QUALITY, q]))`` (baseline JPEG, 4:2:0, OpenCV's defaults, which are
libjpeg-turbo's), in RGB order. Each image is encoded alone, so the result does not depend
on the batch. It replaces a compiled re-implementation of the same arithmetic
(``imaging/codec.py``, byte for byte these results; gone because a user's job was not
1.5x faster with it: docs/performance-gen-data.md).
"""

from __future__ import annotations

import numpy as np

from percopt_cli.imaging.effects._common import _Fx


def _quality(quality) -> int:
    """``quality`` as an int in 1..100, else ValueError."""
    if isinstance(quality, bool) or not isinstance(quality, (int, np.integer)) or not 1 <= quality <= 100:
        raise ValueError(f"JPEG quality must be an integer in 1..100 (got {quality!r})")
    return int(quality)


def jpeg_roundtrip(images: np.ndarray, quality: int, out: np.ndarray | None = None) -> np.ndarray:
    """JPEG-compress and decompress each RGB image ``(n, H, W, 3)`` uint8 at IJG ``quality`` (1..100).

    ``out`` (C-contiguous uint8, the images' shape) receives the result and may be
    ``images`` itself (each image is encoded before its output is written).
    """
    import cv2

    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[3] != 3:
        raise ValueError(f"jpeg_roundtrip needs uint8 images (n, H, W, 3); got {images.dtype} {images.shape}")
    n, h, w, _ = images.shape
    if h < 1 or w < 1:
        raise ValueError(f"jpeg_roundtrip needs images at least 1 x 1; got {h} x {w}")
    quality = _quality(quality)
    if out is None:
        out = np.empty_like(images)
    elif out.shape != images.shape or out.dtype != np.uint8 or not out.flags.c_contiguous:
        raise ValueError(f"out must be a C-contiguous uint8 array of shape {images.shape}")
    if n == 0:
        return out
    src = images if images.flags.c_contiguous else np.ascontiguousarray(images)
    bgr = cv2.cvtColor(src.reshape(n * h, w, 3), cv2.COLOR_RGB2BGR).reshape(n, h, w, 3)  # a copy: out may be images
    params = [cv2.IMWRITE_JPEG_QUALITY, quality]
    # decode straight to RGB, no EXIF orientation pass (the buffer has none): the same bytes as BGR reversed
    flags = getattr(cv2, "IMREAD_COLOR_RGB", None)
    for i in range(n):
        ok, buf = cv2.imencode(".jpg", bgr[i], params)
        if not ok:  # pragma: no cover - OpenCV built without JPEG
            raise RuntimeError("OpenCV could not encode JPEG")
        if flags is None:  # pragma: no cover - OpenCV < 4.10
            out[i] = cv2.imdecode(buf, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)[..., ::-1]
        else:
            out[i] = cv2.imdecode(buf, flags | cv2.IMREAD_IGNORE_ORIENTATION)
    return out


class Jpeg(_Fx):
    """JPEG compression artefacts at ``quality``: :func:`jpeg_roundtrip` (OpenCV per image), deterministic."""

    name = "jpeg"

    def apply(self, frame) -> None:
        images = frame.images
        if images.flags.c_contiguous:
            jpeg_roundtrip(images, int(self.p["quality"]), out=images)
        else:
            images[...] = jpeg_roundtrip(images, int(self.p["quality"]))

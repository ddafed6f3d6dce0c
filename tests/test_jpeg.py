"""The jpeg effect's round trip (imaging/effects/jpeg.py) against OpenCV's encode/decode called the other way (BGR, reversed)."""

from __future__ import annotations

import numpy as np
import pytest

from percopt_cli.imaging.effects import jpeg as J

cv2 = pytest.importorskip("cv2")


def _libjpeg(image: np.ndarray, quality: int) -> np.ndarray:
    """OpenCV's encode then decode of one RGB image (libjpeg-turbo, OpenCV's defaults: 4:2:0, islow, fancy upsampling)."""
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(image[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    assert ok
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]


def _images(n: int, h: int, w: int, seed: int) -> np.ndarray:
    """Half smooth images with mild noise (photo-like), half uniform noise (every coefficient busy)."""
    rng = np.random.default_rng(seed)
    out = rng.integers(0, 256, (n, h, w, 3)).astype(np.uint8)
    for i in range(0, n, 2):
        coarse = rng.integers(0, 256, (max(h // 6, 1) + 2, max(w // 6, 1) + 2, 3)).astype(np.uint8)
        smooth = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC).astype(np.int16)
        out[i] = np.clip(smooth + rng.integers(-12, 13, (h, w, 3)), 0, 255).astype(np.uint8)
    return out


@pytest.mark.parametrize(
    ("h", "w"),
    [(64, 64), (37, 50), (1, 1), (2, 5), (5, 2), (3, 7), (16, 16), (17, 33), (8, 9), (31, 4), (24, 72)],
)
def test_bit_exact_against_opencv_per_image(h, w):
    images = _images(4, h, w, seed=h * 100 + w)
    for quality in (1, 10, 35, 70, 95, 100):
        got = J.jpeg_roundtrip(images, quality)
        for i in range(len(images)):
            ref = _libjpeg(images[i], quality)
            assert np.array_equal(got[i], ref), (h, w, quality, i, int(np.abs(got[i].astype(int) - ref).max()))


def test_every_quality_bit_exact_on_64x64():
    images = _images(2, 64, 64, seed=7)
    for quality in range(1, 101):
        got = J.jpeg_roundtrip(images, quality)
        for i in range(len(images)):
            assert np.array_equal(got[i], _libjpeg(images[i], quality)), quality


def test_independent_of_the_batch_and_deterministic():
    images = _images(10, 40, 24, seed=3)
    whole = J.jpeg_roundtrip(images, 50)
    assert np.array_equal(whole, J.jpeg_roundtrip(images, 50))  # deterministic
    perm = np.random.default_rng(0).permutation(10)
    assert np.array_equal(J.jpeg_roundtrip(images[perm], 50), whole[perm])
    for i in (0, 7):
        assert np.array_equal(J.jpeg_roundtrip(images[i:i + 1], 50)[0], whole[i])
    # in place (out is the input) and into a given array: the same bytes; the input untouched otherwise
    before = images.copy()
    out = np.empty_like(images)
    assert J.jpeg_roundtrip(images, 50, out=out) is out
    assert np.array_equal(out, whole) and np.array_equal(images, before)
    J.jpeg_roundtrip(images, 50, out=images)
    assert np.array_equal(images, whole)


def test_non_contiguous_input_and_empty_batch():
    images = _images(4, 16, 16, seed=5)
    view = images[::2]
    assert not view.flags.c_contiguous
    assert np.array_equal(J.jpeg_roundtrip(view, 60), J.jpeg_roundtrip(np.ascontiguousarray(view), 60))
    assert J.jpeg_roundtrip(images[:0], 60).shape == (0, 16, 16, 3)


def test_lower_quality_larger_error():
    images = _images(6, 32, 32, seed=11)
    err = [np.abs(J.jpeg_roundtrip(images, q).astype(int) - images).mean() for q in (100, 90, 60, 20, 5)]
    assert all(a < b for a, b in zip(err, err[1:])), err


@pytest.mark.parametrize("quality", [0, 101, -5, 2.5, True, "50"])
def test_quality_out_of_range(quality):
    with pytest.raises(ValueError, match=r"JPEG quality must be an integer in 1\.\.100"):
        J.jpeg_roundtrip(np.zeros((1, 8, 8, 3), np.uint8), quality)


@pytest.mark.parametrize(
    "images",
    [np.zeros((1, 8, 8), np.uint8), np.zeros((1, 8, 8, 4), np.uint8), np.zeros((1, 8, 8, 3), np.float32),
     np.zeros((1, 0, 8, 3), np.uint8)],
)
def test_bad_images(images):
    with pytest.raises(ValueError, match="jpeg_roundtrip needs"):
        J.jpeg_roundtrip(images, 50)


def test_bad_out():
    images = np.zeros((2, 8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="out must be a C-contiguous uint8 array"):
        J.jpeg_roundtrip(images, 50, out=np.zeros((2, 8, 8, 3), np.int16))

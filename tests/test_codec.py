"""codec.py: JPEG's lossy path against OpenCV's libjpeg-turbo, image by image (the independent reference)."""

from __future__ import annotations

import numpy as np
import pytest

from percopt_cli.imaging import codec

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
        got = codec.jpeg_roundtrip(images, quality)
        for i in range(len(images)):
            ref = _libjpeg(images[i], quality)
            assert np.array_equal(got[i], ref), (h, w, quality, i, int(np.abs(got[i].astype(int) - ref).max()))


def test_every_quality_bit_exact_on_64x64():
    images = _images(2, 64, 64, seed=7)
    for quality in range(1, 101):
        got = codec.jpeg_roundtrip(images, quality)
        for i in range(len(images)):
            assert np.array_equal(got[i], _libjpeg(images[i], quality)), quality


def test_independent_of_the_batch_and_deterministic():
    images = _images(10, 40, 24, seed=3)
    whole = codec.jpeg_roundtrip(images, 50)
    assert np.array_equal(whole, codec.jpeg_roundtrip(images, 50))  # deterministic
    perm = np.random.default_rng(0).permutation(10)
    assert np.array_equal(codec.jpeg_roundtrip(images[perm], 50), whole[perm])
    for i in (0, 7):
        assert np.array_equal(codec.jpeg_roundtrip(images[i:i + 1], 50)[0], whole[i])
    # in place (out is the input) and into a given array: the same bytes; the input untouched otherwise
    before = images.copy()
    out = np.empty_like(images)
    assert codec.jpeg_roundtrip(images, 50, out=out) is out
    assert np.array_equal(out, whole) and np.array_equal(images, before)
    codec.jpeg_roundtrip(images, 50, out=images)
    assert np.array_equal(images, whole)


def test_non_contiguous_input_and_empty_batch():
    images = _images(4, 16, 16, seed=5)
    view = images[::2]
    assert not view.flags.c_contiguous
    assert np.array_equal(codec.jpeg_roundtrip(view, 60), codec.jpeg_roundtrip(np.ascontiguousarray(view), 60))
    assert codec.jpeg_roundtrip(images[:0], 60).shape == (0, 16, 16, 3)


def test_float_colour_conversion_is_jccolor_for_every_colour():
    # codec._ycc_flat computes jccolor.c's fixed-point sums in float32 (exact below 2^24): check
    # the compiled loop on all 2^24 RGB colours against the integer formulas written out
    from numba import njit

    @njit
    def convert(img, planes, out):  # pragma: no cover - compiled
        n = out.shape[1]
        codec._ycc_flat(img, planes[0], planes[1], planes[2], out[0], out[1], out[2], n)

    v = np.arange(1 << 24, dtype=np.int32)  # every sum below fits in int32
    r, g, b = v >> 16, (v >> 8) & 255, v & 255
    img = np.stack([r, g, b], axis=1).astype(np.uint8).ravel()
    planes = np.empty((3, 1 << 24), np.uint8)
    out = np.empty((3, 1 << 24), np.uint8)
    convert(img, planes, out)
    assert np.array_equal(out[0], (19595 * r + 38470 * g + 7471 * b + 32768) >> 16)
    assert np.array_equal(out[1], (-11059 * r - 21709 * g + 32768 * b + 8421375) >> 16)
    assert np.array_equal(out[2], (32768 * r - 27439 * g - 5329 * b + 8421375) >> 16)


def test_lower_quality_larger_error():
    images = _images(6, 32, 32, seed=11)
    err = [np.abs(codec.jpeg_roundtrip(images, q).astype(int) - images).mean() for q in (100, 90, 60, 20, 5)]
    assert all(a < b for a, b in zip(err, err[1:])), err


def test_quant_tables_follow_jcparam():
    # quality 50 is the Annex K tables themselves; 100 is all ones; 1 clamps at 255 (baseline)
    assert np.array_equal(codec.quant_tables(50), np.stack([codec.LUMA_TABLE, codec.CHROMA_TABLE]))
    assert np.all(codec.quant_tables(100) == 1)
    assert np.all(codec.quant_tables(1) == 255)  # every entry t >= 10: (t 5000 + 50) / 100 >= 500
    # an intermediate quality by the formula written out: scale 200 - 2 * 75 = 50
    assert np.array_equal(codec.quant_tables(75)[0], np.clip((codec.LUMA_TABLE * 50 + 50) // 100, 1, 255))
    assert np.array_equal(codec.quant_tables(10)[1], np.clip((codec.CHROMA_TABLE * 500 + 50) // 100, 1, 255))


def test_reciprocal_quantizer_equals_rounded_division():
    # libjpeg-turbo's multiply-and-shift is the rounded division (x + d / 2) // d for every DCT output
    x = np.arange(0, 1 << 14)[:, None]
    for quality in (1, 13, 50, 87, 100):
        tables = codec.quant_tables(quality)
        f, c, r = codec.reciprocals(tables)
        d = tables.astype(np.int64).reshape(1, -1) << 3
        got = ((x + c.reshape(1, -1)) * f.reshape(1, -1)) >> r.reshape(1, -1)
        assert np.array_equal(got, (x + d // 2) // d), quality


def test_float_quantizer_equals_rounded_division():
    # the kernel's quantizer floor((a + d / 2 + 1/2) fl32(1 / d)) in float32 is (a + d // 2) // d
    # for every DCT output magnitude a < 2^15 and every divisor d = 8 q, q = 1..255
    a = np.arange(0, 1 << 15, dtype=np.int64)[:, None]
    q = np.arange(1, 256, dtype=np.int64)[None, :]
    d = 8 * q
    bias = (d / 2 + 0.5).astype(np.float32)
    rcp = (1.0 / d).astype(np.float32)
    got = np.floor((a.astype(np.float32) + bias) * rcp)
    assert got.dtype == np.float32
    assert np.array_equal(got.astype(np.int64), (a + d // 2) // d)
    # and the kernel's tables are those numbers, repeated once per lane
    qt, b, r = codec._lane_tables(37)
    tables = codec.quant_tables(37)
    assert np.array_equal(qt[:, ::8], tables.astype(np.float32))
    assert np.array_equal(b[:, ::8], (4.0 * tables + 0.5).astype(np.float32))
    assert np.array_equal(r[:, ::8], (1.0 / (8.0 * tables)).astype(np.float32))


@pytest.mark.parametrize("quality", [0, 101, -5, 2.5, True, "50"])
def test_quality_out_of_range(quality):
    with pytest.raises(ValueError, match=r"JPEG quality must be an integer in 1\.\.100"):
        codec.jpeg_roundtrip(np.zeros((1, 8, 8, 3), np.uint8), quality)


@pytest.mark.parametrize(
    "images",
    [np.zeros((1, 8, 8), np.uint8), np.zeros((1, 8, 8, 4), np.uint8), np.zeros((1, 8, 8, 3), np.float32),
     np.zeros((1, 0, 8, 3), np.uint8)],
)
def test_bad_images(images):
    with pytest.raises(ValueError, match="jpeg_roundtrip needs"):
        codec.jpeg_roundtrip(images, 50)


def test_bad_out():
    images = np.zeros((2, 8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="out must be a C-contiguous uint8 array"):
        codec.jpeg_roundtrip(images, 50, out=np.zeros((2, 8, 8, 3), np.int16))

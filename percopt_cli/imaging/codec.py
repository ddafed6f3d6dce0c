"""JPEG's lossy path, with libjpeg-turbo's integer arithmetic, as one compiled loop over a block of images.

:func:`jpeg_roundtrip` returns, for each RGB image, what ``cv2.imdecode(cv2.imencode(".jpg",
image, [IMWRITE_JPEG_QUALITY, q]))`` returns (baseline JPEG, 4:2:0, OpenCV's defaults, which
are libjpeg-turbo's): the lossless Huffman stage is skipped and everything else is done as
libjpeg-turbo does it, with the same integer results at every step (two steps compute
them in float32 where that is exact and faster; each says why it is exact):

1. JFIF RGB -> YCbCr in 16-bit fixed point (``jccolor.c``: ``FIX(0.29900) = 19595`` ...,
   ``ONE_HALF`` for Y and ``ONE_HALF - 1`` for the chroma; every sum is below 2^24, so it is
   computed exactly in float32);
2. the right edge replicated to whole MCUs and the bottom row to whole row groups, chroma
   downsampled 2 x 2 by the box average with the alternating bias 1, 2, 1, 2 ... of
   ``jcsample.c`` ``h2v2_downsample``, the last chroma row replicated to the iMCU height
   (``jcprepct.c``);
3. per 8 x 8 block: level shift by 128, the islow integer forward DCT (``jfdctint.c``,
   ``CONST_BITS = 13``, ``PASS1_BITS = 2``; outputs scaled by 8), quantization by
   ``8 q`` rounded as libjpeg-turbo's reciprocal multiply rounds (``jcdctmgr.c``
   ``compute_reciprocal`` and ``quantize``: ``(|x| + c) f >> r = (|x| + 4 q) // 8 q``, the
   sign restored; computed as a float32 multiply by ``1 / 8 q``, exact for every 16-bit
   ``x`` and every ``q``, see :func:`_lane_tables`), where ``q`` is the Annex K
   table scaled by the IJG quality (``jcparam.c``: ``5000 / Q`` below 50, ``200 - 2 Q``
   above, ``(t s + 50) / 100`` clamped to 1..255, baseline);
4. dequantization and the islow integer inverse DCT (``jidctint.c``), clamped to 0..255
   (the saturating packs of libjpeg-turbo's SIMD path; the C table differs only for
   outputs beyond -384..383, which real images do not produce);
5. chroma upsampled by the "fancy" triangle filter (``jdsample.c`` ``h2v2_fancy_upsample``:
   ``(3 a + b)`` column sums, ``(3 s + s' + 8) >> 4`` and ``+ 7`` alternately, edges and the
   bottom row replicated by the context pointers of ``jdmainct.c``), or by replication when
   the chroma is at most two samples wide (``jdsample.c`` uses ``h2v2_upsample`` then); the
   merged upsampler (``jdmerge.c``) is not used because ``do_fancy_upsampling`` is on;
6. YCbCr -> RGB with ``jdcolor.c``'s tables (``FIX(1.40200)`` ..., arithmetic shifts).

The result is byte for byte OpenCV's (libjpeg-turbo 3.1.2, AVX2 SIMD) on every image, size
and quality tested (tests/test_codec.py), about 4.5x faster than the mosaic encode/decode of
:func:`percopt_cli.imaging.effects.jpeg` on the renderer's 64 x 64 blocks of 682 (about 13 against
59 µs per image; benchmarks/bench_codec.py, docs/performance-perception.md). Each image is
processed alone, so the result does not depend on the batch.

Layout of the kernel: the DCT passes run over 8 blocks at a time, one block per lane of an
``int32`` vector (``ws[64 * 8]``: coefficient position major, block minor), so the 8-point
butterflies are plain vertical integer operations that LLVM vectorizes; the samples live in
uint8 planes (luma; Cb then Cr side by side) whose rows hold whole groups of 8 blocks; a
block row is gathered and scattered by one 64-byte shuffle per plane row
(:func:`_transpose8`). Colour conversion and upsampling run over whole planes at once
rather than row by row (a row loop of 32 or 64 samples costs as much in set-up as in
work). Sums are cast back to ``int32`` before each shift (numba would otherwise widen them
to ``int64`` and run 4 lanes instead of 8), and loops index views with loop counters only
(an index such as ``plane[m - cw]`` keeps numba's negative-index test and runs scalar).

numba is imported at the top of this module; :class:`percopt_cli.imaging.effects.Jpeg` imports the
module only when it first compresses images, so the CLI's other commands do not pay for it.
Kernels are cached on disk (``cache=True``).
"""

from __future__ import annotations

import functools

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

__all__ = ["jpeg_roundtrip", "quant_tables", "reciprocals", "LUMA_TABLE", "CHROMA_TABLE"]

LUMA_TABLE = np.array([
    16, 11, 10, 16, 24, 40, 51, 61,
    12, 12, 14, 19, 26, 58, 60, 55,
    14, 13, 16, 24, 40, 57, 69, 56,
    14, 17, 22, 29, 51, 87, 80, 62,
    18, 22, 37, 56, 68, 109, 103, 77,
    24, 35, 55, 64, 81, 104, 113, 92,
    49, 64, 78, 87, 103, 121, 120, 101,
    72, 92, 95, 98, 112, 100, 103, 99,
], np.int32)
"""JPEG Annex K.1 luminance quantization table, natural (row-major) order."""

CHROMA_TABLE = np.array([
    17, 18, 24, 47, 99, 99, 99, 99,
    18, 21, 26, 66, 99, 99, 99, 99,
    24, 26, 56, 99, 99, 99, 99, 99,
    47, 66, 99, 99, 99, 99, 99, 99,
    99, 99, 99, 99, 99, 99, 99, 99,
    99, 99, 99, 99, 99, 99, 99, 99,
    99, 99, 99, 99, 99, 99, 99, 99,
    99, 99, 99, 99, 99, 99, 99, 99,
], np.int32)
"""JPEG Annex K.2 chrominance quantization table, natural order."""


def quant_tables(quality: int) -> np.ndarray:
    """The luma and chroma quantization tables ``(2, 64)`` int32 of IJG ``quality`` (1..100), baseline.

    ``jcparam.c``: ``s = 5000 / Q`` for ``Q < 50``, else ``200 - 2 Q``; each entry
    ``(t s + 50) / 100`` (integer division) clamped to ``1..255`` (``force_baseline``).
    """
    q = _quality(quality)
    scale = 5000 // q if q < 50 else 200 - 2 * q
    tables = np.stack([LUMA_TABLE, CHROMA_TABLE]).astype(np.int64)
    return np.clip((tables * scale + 50) // 100, 1, 255).astype(np.int32)


def _quality(quality) -> int:
    """``quality`` as an int in 1..100, else ValueError."""
    if isinstance(quality, bool) or not isinstance(quality, (int, np.integer)) or not 1 <= quality <= 100:
        raise ValueError(f"JPEG quality must be an integer in 1..100 (got {quality!r})")
    return int(quality)


def reciprocals(tables: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """libjpeg-turbo's division-free quantizer for the divisors ``8 q``: ``(recip, corr, shift)`` int32.

    ``jcdctmgr.c`` ``compute_reciprocal`` (16-bit ``DCTELEM``): ``b`` = index of the top bit
    of ``d = 8 q``, ``r = 16 + b``, ``f = 2^r // d``; ``c = d // 2``; if ``2^r % d == 0``
    then ``f //= 2`` and ``r -= 1``, elif the remainder is at most ``d // 2`` then
    ``c += 1``, else ``f += 1``. The quantized value of ``x`` is ``sign(x) ((|x| + c) f >> r)``.
    """
    d = (np.asarray(tables, np.int64) << 3).ravel()
    recip = np.empty_like(d)
    corr = np.empty_like(d)
    shift = np.empty_like(d)
    for i, div in enumerate(d.tolist()):
        r = 16 + div.bit_length() - 1
        fq, fr = divmod(1 << r, div)
        c = div // 2
        if fr == 0:
            fq >>= 1
            r -= 1
        elif fr <= div // 2:
            c += 1
        else:
            fq += 1
        recip[i], corr[i], shift[i] = fq, c, r
    shape = np.shape(tables)
    return (recip.reshape(shape).astype(np.int32), corr.reshape(shape).astype(np.int32),
            shift.reshape(shape).astype(np.int32))


def jpeg_roundtrip(images: np.ndarray, quality: int, out: np.ndarray | None = None) -> np.ndarray:
    """JPEG-compress and decompress each image as libjpeg-turbo does (baseline, 4:2:0, IJG ``quality``).

    Parameters
    ----------
    images : ndarray, shape (n, H, W, 3), uint8
        RGB images, any ``H, W >= 1``.
    quality : int
        IJG quality 1..100 (``cv2.IMWRITE_JPEG_QUALITY``).
    out : ndarray, shape (n, H, W, 3), uint8, optional
        Where to write the result; may be ``images`` itself (each image is read whole
        before its output is written).

    Returns
    -------
    ndarray, shape (n, H, W, 3), uint8
        ``decode(encode(x))`` per image, equal byte for byte to OpenCV's
        ``cv2.imdecode(cv2.imencode(".jpg", x_bgr, [cv2.IMWRITE_JPEG_QUALITY, quality]))``
        in RGB order.

    Notes
    -----
    The lossy path only: Huffman coding is lossless, so it is skipped. See the module
    docstring for the steps and the libjpeg-turbo sources each one follows.
    """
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
    _roundtrip(src.reshape(n, h * w * 3), out.reshape(n, h * w * 3), h, w, *_lane_tables(quality))
    return out


@functools.cache
def _lane_tables(quality: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The quantizer of :func:`_blocks`: ``(q, bias, rcp)``, each ``(2, 512)`` float32, every entry repeated 8 times (one per lane).

    For the divisor ``d = 8 q`` of each coefficient: ``bias = d / 2 + 1/2`` and ``rcp =
    fl32(1 / d)``. For every integer ``0 <= a < 2^15`` (the DCT outputs of 8-bit samples fit
    in 16 bits), ``floor((a + bias) rcp) = (a + d // 2) // d`` in float32 arithmetic: the
    value is ``a / d + 1 / (2 d)`` within a relative error of ``2^-23``, which stays inside
    the ``1 / (2 d)`` margin on either side of an integer (checked for every ``a`` and ``q``
    in tests/test_codec.py). That is libjpeg-turbo's reciprocal quantizer (:func:`reciprocals`:
    the same rounded division) without 32-bit integer multiplies.
    """
    tables = quant_tables(quality).astype(np.float64)
    d = 8.0 * tables
    return tuple(np.ascontiguousarray(np.repeat(t.astype(np.float32), 8, axis=1))
                 for t in (tables, d / 2 + 0.5, 1.0 / d))


# --------------------------------------------------------------------------------------
# compiled kernels

# jfdctint.c / jidctint.c constants (CONST_BITS = 13)
F0298 = 2446
F0390 = 3196
F0541 = 4433
F0765 = 6270
F0899 = 7373
F1175 = 9633
F1501 = 12299
F1847 = 15137
F1961 = 16069
F2053 = 16819
F2562 = 20995
F3072 = 25172


@intrinsic
def _transpose8(typingctx, dst, src):  # pragma: no cover - compiled
    """Store at address ``dst`` the 8 x 8 byte transpose of the 64 bytes at address ``src``: ``dst[8 c + j] = src[8 j + c]``.

    One generic LLVM ``shufflevector`` of a 64-byte vector, which LLVM lowers for the CPU it
    compiles for (AVX2: byte shuffles and blends of 32-byte halves; a CPU with AVX-512 VBMI:
    one ``vpermb``), the same bytes on every target. ``dst`` and ``src`` do not overlap.
    """
    sig = types.void(types.intp, types.intp)

    def codegen(context, builder, signature, args):
        d, s = args
        vec = ir.VectorType(ir.IntType(8), 64)
        x = builder.load(builder.inttoptr(s, ir.PointerType()), align=1, typ=vec)
        mask = ir.Constant(ir.VectorType(ir.IntType(32), 64), [8 * (p % 8) + p // 8 for p in range(64)])
        builder.store(builder.shuffle_vector(x, x, mask), builder.inttoptr(d, ir.PointerType()), align=1)

    return sig, codegen


@njit(cache=True, nogil=True, inline="always")
def _fdct8(d0, d1, d2, d3, d4, d5, d6, d7):  # pragma: no cover - compiled
    """One 8-point pass of jfdctint.c ``jpeg_fdct_islow``, before descaling.

    Returns the outputs 0..7 in natural order: 0 and 4 unscaled (``tmp10 +- tmp11``), the
    others scaled by ``2^13`` (CONST_BITS), all exact int32 sums.
    """
    tmp0 = np.int32(d0 + d7)
    tmp7 = np.int32(d0 - d7)
    tmp1 = np.int32(d1 + d6)
    tmp6 = np.int32(d1 - d6)
    tmp2 = np.int32(d2 + d5)
    tmp5 = np.int32(d2 - d5)
    tmp3 = np.int32(d3 + d4)
    tmp4 = np.int32(d3 - d4)
    tmp10 = np.int32(tmp0 + tmp3)
    tmp13 = np.int32(tmp0 - tmp3)
    tmp11 = np.int32(tmp1 + tmp2)
    tmp12 = np.int32(tmp1 - tmp2)
    z1 = np.int32((tmp12 + tmp13) * F0541)
    o2 = np.int32(z1 + tmp13 * F0765)
    o6 = np.int32(z1 - tmp12 * F1847)
    z1 = np.int32(tmp4 + tmp7)
    z2 = np.int32(tmp5 + tmp6)
    z3 = np.int32(tmp4 + tmp6)
    z4 = np.int32(tmp5 + tmp7)
    z5 = np.int32((z3 + z4) * F1175)
    z1 = np.int32(z1 * -F0899)
    z2 = np.int32(z2 * -F2562)
    z3 = np.int32(z3 * -F1961 + z5)
    z4 = np.int32(z4 * -F0390 + z5)
    o7 = np.int32(tmp4 * F0298 + z1 + z3)
    o5 = np.int32(tmp5 * F2053 + z2 + z4)
    o3 = np.int32(tmp6 * F3072 + z2 + z3)
    o1 = np.int32(tmp7 * F1501 + z1 + z4)
    return np.int32(tmp10 + tmp11), o1, o2, o3, np.int32(tmp10 - tmp11), o5, o6, o7


@njit(cache=True, nogil=True, inline="always")
def _idct8(i0, i1, i2, i3, i4, i5, i6, i7):  # pragma: no cover - compiled
    """One 8-point pass of jidctint.c ``jpeg_idct_islow``, before descaling (outputs 0..7, scaled by 2^13)."""
    z1 = np.int32((i2 + i6) * F0541)
    tmp2 = np.int32(z1 - i6 * F1847)
    tmp3 = np.int32(z1 + i2 * F0765)
    tmp0 = np.int32((i0 + i4) << 13)
    tmp1 = np.int32((i0 - i4) << 13)
    tmp10 = np.int32(tmp0 + tmp3)
    tmp13 = np.int32(tmp0 - tmp3)
    tmp11 = np.int32(tmp1 + tmp2)
    tmp12 = np.int32(tmp1 - tmp2)
    z1 = np.int32(i7 + i1)
    z2 = np.int32(i5 + i3)
    z3 = np.int32(i7 + i3)
    z4 = np.int32(i5 + i1)
    z5 = np.int32((z3 + z4) * F1175)
    z4 = np.int32(z4 * -F0390 + z5)
    z3 = np.int32(z3 * -F1961 + z5)
    z1 = np.int32(z1 * -F0899)
    z2 = np.int32(z2 * -F2562)
    t3 = np.int32(i1 * F1501 + z1 + z4)
    t2 = np.int32(i3 * F3072 + z2 + z3)
    t1 = np.int32(i5 * F2053 + z2 + z4)
    t0 = np.int32(i7 * F0298 + z1 + z3)
    return (np.int32(tmp10 + t3), np.int32(tmp11 + t2), np.int32(tmp12 + t1), np.int32(tmp13 + t0),
            np.int32(tmp13 - t0), np.int32(tmp12 - t1), np.int32(tmp11 - t2), np.int32(tmp10 - t3))


@njit(cache=True, nogil=True, inline="always")
def _out(x):  # pragma: no cover - compiled
    """Final IDCT output: ``DESCALE(x, 18) + 128`` clamped to 0..255 (the saturating packs of the SIMD path)."""
    return np.int32(min(max((np.int32(x + 131072) >> 18) + 128, 0), 255))


@njit(cache=True, nogil=True, inline="always")
def _i32(x):  # pragma: no cover - compiled
    """Truncate to int32 (numba widens int32 arithmetic to int64; the casts keep LLVM's vectors in int32)."""
    return np.int32(x)


# RGB -> YCbCr in float32, exactly. jccolor.c's conversion is a sum of products of 8-bit
# samples and 16-bit fixed-point constants, then an arithmetic shift by 16. With the
# constants divided by 2^16 (a power of two: exact), every product and every partial sum
# below, in the order written (numba does not reassociate floating point), is an integer
# of magnitude below 2^24 divided by 2^16, which float32 holds exactly; the sums are never
# negative, so truncation is the shift. The float32 form is therefore the integer formula
# bit for bit (tests/test_codec.py checks all 2^24 colours) and avoids 32-bit integer
# multiplies, which x86 runs at half the rate of float ones (1.6 against 2.1 us per
# 64 x 64 image).

# jccolor.c's constants over 2^16 (exact in float32): FIX(0.29900) / 2^16 ...
_K_YR = np.float32(19595.0 / 65536.0)
_K_YG = np.float32(38470.0 / 65536.0)
_K_YB = np.float32(7471.0 / 65536.0)
_K_HALF = np.float32(0.5)  # ONE_HALF / 2^16 and FIX(0.5) / 2^16
_K_C0 = np.float32(8421375.0 / 65536.0)  # ((128 << 16) + ONE_HALF - 1) / 2^16
_K_CBR = np.float32(11059.0 / 65536.0)
_K_CBG = np.float32(21709.0 / 65536.0)
_K_CRG = np.float32(27439.0 / 65536.0)
_K_CRB = np.float32(5329.0 / 65536.0)


@njit(cache=True, nogil=True, inline="always")
def _ycc_flat(img, rp, gp, bp, yf, cbf, crf, npx):  # pragma: no cover - compiled
    """RGB -> YCbCr (jccolor.c ``rgb_ycc_convert``) of ``npx`` interleaved pixels ``img`` into the planes ``yf, cbf, crf``.

    ``Y = (19595 R + 38470 G + 7471 B + 32768) >> 16``, ``Cb = (-11059 R - 21709 G + 32768 B
    + 8421375) >> 16``, ``Cr = (32768 R - 27439 G - 5329 B + 8421375) >> 16`` (``FIX(0.29900)``
    ..., ``(128 << 16) + ONE_HALF - 1`` for the chroma). The three sums lie in [0, 2^24) and
    so do their partial sums in this order; computed with the constants divided by 2^16
    (exact: a power of two), each partial sum is that integer divided by 2^16, exact in
    float32, and truncation is the floor. The pixels are first split into the planes
    ``rp, gp, bp`` (one byte shuffle loop), so the arithmetic loop reads contiguous bytes.
    """
    for i in range(npx):
        rp[i] = img[3 * i]
        gp[i] = img[3 * i + 1]
        bp[i] = img[3 * i + 2]
    for i in range(npx):
        r = np.float32(rp[i])
        g = np.float32(gp[i])
        b = np.float32(bp[i])
        yf[i] = np.uint8(np.int32((_K_YR * r + _K_YG * g) + (_K_YB * b + _K_HALF)))
        cbf[i] = np.uint8(np.int32(((_K_C0 - _K_CBR * r) - _K_CBG * g) + _K_HALF * b))
        crf[i] = np.uint8(np.int32(((_K_C0 + _K_HALF * r) - _K_CRG * g) - _K_CRB * b))


@njit(cache=True, nogil=True, inline="always")
def _downsample_row(c0, c1, out, w, n):  # pragma: no cover - compiled
    """jcsample.c ``h2v2_downsample`` of one row pair: ``out[x] = (c0[2x] + c0[2x+1] + c1[2x] + c1[2x+1] + bias) >> 2``.

    Bias 1, 2, 1, 2 ...; ``n`` outputs from rows of ``w`` samples, the columns beyond ``w - 1``
    replicating the last one (jcsample.c ``expand_right_edge``).
    """
    m = w // 2  # outputs whose two columns lie inside the row
    for x in range(m):
        s = np.int32(np.int32(np.int32(c0[2 * x]) + np.int32(c0[2 * x + 1])) + np.int32(np.int32(c1[2 * x]) + np.int32(c1[2 * x + 1])))
        out[x] = np.uint8(np.int32(np.int32(s + np.int32(1 + (np.int32(x) & 1))) >> 2))
    for x in range(m, n):
        a, b = min(2 * x, w - 1), min(2 * x + 1, w - 1)
        out[x] = np.uint8(np.int32(np.int32(np.int32(c0[a]) + c0[b] + c1[a] + c1[b] + 1 + (x & 1)) >> 2))


@njit(cache=True, nogil=True, inline="always")
def _encode_planes(img, h, w, lum, lw, ph, chrm, cw, crx, ch, rgb, yf, cbf, crf):  # pragma: no cover - compiled
    """Colour conversion and downsampling of one flat image into the sample planes.

    The whole image is converted at once into the full-resolution planes ``yf, cbf, crf``
    (``h * w`` each); then luma goes into ``lum`` (rows of ``lw``, ``ph`` rows, the right
    edge replicated to whole MCUs) and the downsampled Cb into ``chrm`` columns ``0:crx``, Cr
    into ``crx:2 crx`` (rows of ``cw``, ``ch`` rows). A missing last odd row repeats the
    one above (jcprepct.c pads the row group), the last luma row is repeated to whole blocks
    and the last chroma row to the iMCU height (jcprepct.c ``expand_bottom_edge``).
    """
    npx = h * w
    sw = 2 * crx
    direct = lw == w  # the luma plane is the image's rows (then sw == w): Y straight into it
    _ycc_flat(img, rgb[:npx], rgb[npx:], rgb[2 * npx:], lum if direct else yf, cbf, crf, npx)
    if not direct:
        for y in range(h):
            row = lum[y * lw:]
            src = yf[y * w:]
            for x in range(w):
                row[x] = src[x]
            for x in range(w, sw):
                row[x] = src[w - 1]
    hc = (h + 1) // 2
    for k in range(2 * hc):  # Cb rows, then Cr rows
        cy = k % hc
        src = cbf if k < hc else crf
        _downsample_row(src[2 * cy * w:], src[min(2 * cy + 1, h - 1) * w:], chrm[cy * cw + (k // hc) * crx:], w, crx)
    # (copies by loops: a slice assignment of an array compiles numba's broadcasting, seconds of compile)
    for y in range(h, ph):
        for x in range(lw):
            lum[y * lw + x] = lum[(h - 1) * lw + x]
    for cy in range(hc, ch):
        for x in range(cw):
            chrm[cy * cw + x] = chrm[(hc - 1) * cw + x]


@njit(cache=True, nogil=True)
def _code_row(ws, qt, bias, rcp):  # pragma: no cover - compiled
    """The lossy path of 8 blocks in ``ws`` (:func:`_blocks`' layout), in place: forward DCT, quantization, inverse DCT.

    A kernel of its own, called once per row of 8 blocks, rather than an inlined helper
    (numba's inliner copies a helper's IR block by block with its whole scope: a second
    of compile for this code).
    """
    # forward DCT, pass 1: rows, PASS1_BITS = 2 up, CONST_BITS - PASS1_BITS = 11 down
    for r in range(8):
        b = r * 64
        for j in range(8):
            o0, o1, o2, o3, o4, o5, o6, o7 = _fdct8(
                ws[b + j], ws[b + 8 + j], ws[b + 16 + j], ws[b + 24 + j],
                ws[b + 32 + j], ws[b + 40 + j], ws[b + 48 + j], ws[b + 56 + j])
            ws[b + j] = np.int32(o0 << 2)
            ws[b + 8 + j] = np.int32(o1 + 1024) >> 11
            ws[b + 16 + j] = np.int32(o2 + 1024) >> 11
            ws[b + 24 + j] = np.int32(o3 + 1024) >> 11
            ws[b + 32 + j] = np.int32(o4 << 2)
            ws[b + 40 + j] = np.int32(o5 + 1024) >> 11
            ws[b + 48 + j] = np.int32(o6 + 1024) >> 11
            ws[b + 56 + j] = np.int32(o7 + 1024) >> 11
    # pass 2: columns, PASS1_BITS = 2 down for outputs 0 and 4, CONST_BITS + PASS1_BITS = 15 for the rest
    for c in range(8):
        b = c * 8
        for j in range(8):
            o0, o1, o2, o3, o4, o5, o6, o7 = _fdct8(
                ws[b + j], ws[b + 64 + j], ws[b + 128 + j], ws[b + 192 + j],
                ws[b + 256 + j], ws[b + 320 + j], ws[b + 384 + j], ws[b + 448 + j])
            ws[b + j] = np.int32(o0 + 2) >> 2
            ws[b + 64 + j] = np.int32(o1 + 16384) >> 15
            ws[b + 128 + j] = np.int32(o2 + 16384) >> 15
            ws[b + 192 + j] = np.int32(o3 + 16384) >> 15
            ws[b + 256 + j] = np.int32(o4 + 2) >> 2
            ws[b + 320 + j] = np.int32(o5 + 16384) >> 15
            ws[b + 384 + j] = np.int32(o6 + 16384) >> 15
            ws[b + 448 + j] = np.int32(o7 + 16384) >> 15
    # quantization (jcdctmgr.c: |x| / 8 q rounded, sign restored; float32, _lane_tables), dequantization (exact)
    for k in range(512):
        x = ws[k]
        t = np.int32(np.floor((np.float32(abs(x)) + bias[k]) * rcp[k]) * qt[k])
        ws[k] = t if x >= 0 else np.int32(-t)
    # inverse DCT, pass 1: columns, CONST_BITS - PASS1_BITS = 11 down
    for c in range(8):
        b = c * 8
        for j in range(8):
            o0, o1, o2, o3, o4, o5, o6, o7 = _idct8(
                ws[b + j], ws[b + 64 + j], ws[b + 128 + j], ws[b + 192 + j],
                ws[b + 256 + j], ws[b + 320 + j], ws[b + 384 + j], ws[b + 448 + j])
            ws[b + j] = np.int32(o0 + 1024) >> 11
            ws[b + 64 + j] = np.int32(o1 + 1024) >> 11
            ws[b + 128 + j] = np.int32(o2 + 1024) >> 11
            ws[b + 192 + j] = np.int32(o3 + 1024) >> 11
            ws[b + 256 + j] = np.int32(o4 + 1024) >> 11
            ws[b + 320 + j] = np.int32(o5 + 1024) >> 11
            ws[b + 384 + j] = np.int32(o6 + 1024) >> 11
            ws[b + 448 + j] = np.int32(o7 + 1024) >> 11
    # pass 2: rows, CONST_BITS + PASS1_BITS + 3 = 18 down, + 128, clamped
    for r in range(8):
        b = r * 64
        for j in range(8):
            o0, o1, o2, o3, o4, o5, o6, o7 = _idct8(
                ws[b + j], ws[b + 8 + j], ws[b + 16 + j], ws[b + 24 + j],
                ws[b + 32 + j], ws[b + 40 + j], ws[b + 48 + j], ws[b + 56 + j])
            ws[b + j] = _out(o0)
            ws[b + 8 + j] = _out(o1)
            ws[b + 16 + j] = _out(o2)
            ws[b + 24 + j] = _out(o3)
            ws[b + 32 + j] = _out(o4)
            ws[b + 40 + j] = _out(o5)
            ws[b + 48 + j] = _out(o6)
            ws[b + 56 + j] = _out(o7)


# _blocks: measured and not kept, each slower here: fusing the transposes into the first and
# last passes, fusing the column passes with the quantization, int16 or int8 work arrays, 16
# lanes, 64-bit byte transposes, one loop over each DCT's two passes (8-11 %). The row's lossy
# path is the kernel _code_row, not an inlined helper (see there); as a kernel of its own it
# also runs 5 % faster than as _blocks' body (benchmarks/bench_kernels.py).
@njit(cache=True, nogil=True)
def _blocks(plane, pw, nby, nbx, qt, bias, rcp, ws, tb):  # pragma: no cover - compiled
    """Code and decode the ``nby x nbx`` blocks of ``plane`` in place (flat uint8, rows of ``pw``), 8 blocks at a time.

    For each row of 8 blocks, ``ws[(8 u + v) * 8 + j]`` holds coefficient ``(u, v)`` of block
    ``j``: the 8-point passes are vertical int32 operations over the 8 lanes; the quantizer
    tables come repeated 8 times (one entry per lane).
    """
    for by in range(nby):
        for bx in range(0, nbx, 8):
            # gather block j's sample (r, c) to tb[(8 r + c) * 8 + j] (a byte transpose per row), level-shift into ws
            src = plane.ctypes.data + 8 * by * pw + 8 * bx
            dst = tb.ctypes.data
            for r in range(8):
                _transpose8(dst + 64 * r, src + pw * r)
            for k in range(512):
                ws[k] = np.int32(tb[k]) - 128
            _code_row(ws, qt, bias, rcp)
            # scatter back into the plane (the transpose is its own inverse)
            for k in range(512):
                tb[k] = np.uint8(ws[k])
            for r in range(8):
                _transpose8(src + pw * r, dst + 64 * r)


@njit(cache=True, nogil=True, inline="always")
def _sat(x):  # pragma: no cover - compiled
    """``x`` clamped to 0..255 as uint8 (jdmaster.c's sample_range_limit)."""
    return np.uint8(np.int32(min(max(x, 0), 255)))


@njit(cache=True, nogil=True, inline="always")
def _upsample_planes(chrm, cw, crx, h, w, se, so, ue, uo):  # pragma: no cover - compiled
    """Chroma upsampled 2 x 2 (jdsample.c; jdmainct.c's context rows) for the even output rows into ``ue``, the odd into ``uo``.

    Chroma row ``ci`` (``chrm``, rows of ``cw``: Cb at ``0:crx``, Cr at ``crx:2 crx``) gives
    output rows ``2 ci`` and ``2 ci + 1``; its upsampled Cb is ``u[2 ci cw:][:2 wc]`` and Cr
    ``u[2 ci cw + 2 crx:][:2 wc]``, ``u`` = ``ue`` or ``uo`` (int32, ``2 hc cw`` each).

    ``h2v2_fancy_upsample`` when the chroma is more than 2 samples wide: the column sums
    ``s = 3 c + n`` with the next-nearer row ``n`` the one above for even output rows and
    below for odd ones (the first and last rows their own neighbours), then ``(3 s + s_left
    + 8) >> 4`` and ``(3 s + s_right + 7) >> 4``, the edge columns their own neighbours.
    Both steps run over the whole plane at once (``se``, ``so``: the sums, one sample of
    margin each end), Cb and Cr and the padding columns alike, and then the four edge
    outputs of each row are redone; four flat loops instead of four per output row.
    Otherwise ``h2v2_upsample``, plain replication (libjpeg-turbo's choice for chroma at
    most 2 wide).
    """
    hc = (h + 1) // 2
    wc = (w + 1) // 2
    nm = hc * cw
    if wc <= 2:
        for m in range(nm):
            ue[2 * m] = chrm[m]
            ue[2 * m + 1] = chrm[m]
            uo[2 * m] = chrm[m]
            uo[2 * m + 1] = chrm[m]
        return
    # (views and loop-counter indices only: numba's negative-index test then folds away and
    # LLVM vectorizes; an index such as ``m - cw`` keeps the test and runs scalar)
    first, rest, last = chrm[:cw], chrm[cw:nm], chrm[nm - cw:nm]
    se1, so1 = se[1:], so[1:]
    for m in range(cw):  # the first row is its own upper neighbour, the last its own lower one
        se1[m] = np.int32(4 * np.int32(first[m]))
    below = se1[cw:]
    for m in range(nm - cw):
        below[m] = np.int32(3 * np.int32(rest[m]) + chrm[m])
    for m in range(nm - cw):
        so1[m] = np.int32(3 * np.int32(chrm[m]) + rest[m])
    tail = so1[nm - cw:]
    for m in range(cw):
        tail[m] = np.int32(4 * np.int32(last[m]))
    for m in range(nm):
        t = np.int32(3 * se1[m])
        ue[2 * m] = np.int32(np.int32(t + se[m] + 8) >> 4)
        ue[2 * m + 1] = np.int32(np.int32(t + se[m + 2] + 7) >> 4)
    for m in range(nm):
        t = np.int32(3 * so1[m])
        uo[2 * m] = np.int32(np.int32(t + so[m] + 8) >> 4)
        uo[2 * m + 1] = np.int32(np.int32(t + so[m + 2] + 7) >> 4)
    for ci in range(hc):  # the edge columns: their own neighbours
        for m0 in (ci * cw, ci * cw + crx):
            m1 = m0 + wc - 1
            ue[2 * m0] = np.int32(np.int32(4 * se[1 + m0] + 8) >> 4)
            uo[2 * m0] = np.int32(np.int32(4 * so[1 + m0] + 8) >> 4)
            ue[2 * m1 + 1] = np.int32(np.int32(4 * se[1 + m1] + 7) >> 4)
            uo[2 * m1 + 1] = np.int32(np.int32(4 * so[1 + m1] + 7) >> 4)


@njit(cache=True, nogil=True, inline="always")
def _ycc_rgb(o, ly, ub, ur, w):  # pragma: no cover - compiled
    """YCbCr -> RGB (jdcolor.c ``ycc_rgb_convert``) of one row: ``o[:3 w]`` from ``ly[:w]``, ``ub``, ``ur``."""
    for x in range(w):
        yy = np.int32(ly[x])
        cb = np.int32(ub[x] - 128)
        cr = np.int32(ur[x] - 128)
        o[3 * x] = _sat(np.int32(yy + np.int32(np.int32(np.int32(91881 * cr) + 32768) >> 16)))
        o[3 * x + 1] = _sat(np.int32(yy + np.int32(np.int32(np.int32(np.int32(-22554 * cb) - np.int32(46802 * cr)) + 32768) >> 16)))
        o[3 * x + 2] = _sat(np.int32(yy + np.int32(np.int32(np.int32(116130 * cb) + 32768) >> 16)))


@njit(cache=True, nogil=True, inline="always")
def _ycc_rgb_planes(lum, lw, ue, uo, cw, crx, h, w, o):  # pragma: no cover - compiled
    """:func:`_ycc_rgb` of every row into the flat RGB image ``o`` (chroma of :func:`_upsample_planes`)."""
    for y in range(h):
        u = ue if (y & 1) == 0 else uo
        c = 2 * (y >> 1) * cw
        _ycc_rgb(o[3 * w * y:], lum[y * lw:], u[c:], u[c + 2 * crx:], w)


@njit(cache=True, nogil=True)
def _roundtrip(images, out, h, w, tables, bias, rcp):  # pragma: no cover - compiled
    """The whole lossy path of each image of ``images (n, H * W * 3)`` uint8 into ``out`` (same shape)."""
    n = images.shape[0]
    nby = (h + 7) // 8  # luma blocks
    nbx = (w + 7) // 8
    cby = (h + 15) // 16  # chroma blocks (one per MCU)
    cbx = (w + 15) // 16
    sw = 16 * cbx  # full-resolution rows: whole MCUs across
    lw = max(64 * ((nbx + 7) // 8), sw)  # luma plane row: whole groups of 8 blocks
    crx = 8 * cbx  # chroma plane row: Cb samples, then Cr samples from crx, whole groups of 8 blocks
    cw = 64 * ((2 * cbx + 7) // 8)
    lum = np.zeros(8 * nby * lw, np.uint8)
    chrm = np.zeros(8 * cby * cw, np.uint8)
    yf = np.empty(h * w, np.uint8)  # full-resolution planes
    cbf = np.empty(h * w, np.uint8)
    crf = np.empty(h * w, np.uint8)
    ws = np.empty(512, np.int32)
    tb = np.empty(512, np.uint8)  # the 8 blocks' samples, transposed
    rgb = np.empty(3 * h * w, np.uint8)  # the image's R, G, B planes
    hc = (h + 1) // 2
    se = np.zeros(hc * cw + 2, np.int32)  # column sums of the fancy upsampler (one sample of margin each end)
    so = np.zeros(hc * cw + 2, np.int32)
    ue = np.empty(2 * hc * cw, np.int32)  # upsampled chroma of the even and the odd output rows
    uo = np.empty(2 * hc * cw, np.int32)
    for i in range(n):
        img = images[i]
        o = out[i]
        _encode_planes(img, h, w, lum, lw, 8 * nby, chrm, cw, crx, 8 * cby, rgb, yf, cbf, crf)
        _blocks(lum, lw, nby, nbx, tables[0], bias[0], rcp[0], ws, tb)
        _blocks(chrm, cw, cby, 2 * cbx, tables[1], bias[1], rcp[1], ws, tb)
        _upsample_planes(chrm, cw, crx, h, w, se, so, ue, uo)
        _ycc_rgb_planes(lum, lw, ue, uo, cw, crx, h, w, o)

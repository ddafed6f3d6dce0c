"""Compiled per-image loops of the ``realistic`` / ``hard`` effects of :mod:`percopt_cli.imaging.effects` (numba).

Each effect's pixel work for a block of images is one call here: a loop over the images
and, inside, over the pixels each one touches, in compiled code (``nogil``, no block-sized
temporary). The small per-object decisions (where a red car parks, which tree, which
shadow mask) stay in numpy in effects.py, on ``(n,)`` or ``(n, k)`` arrays; the kernels
only blend. Their arithmetic is numpy's on the same dtypes, operation for operation
(float32 blends with float32 constants, float64 where numpy promoted, round-half-even,
saturating uint8), so the images are the same bytes as the numpy implementation that
preceded them (tests/fx_reference.py, checked by tests/test_effects.py). No ``fastmath``
(it would let LLVM reorder or fuse the float operations) and no ``parallel``. The one
exception, :func:`photometric_vbmi`, replaces the photometric pass's float32 steps by integer
formulas and byte tables that equal them on every input (proved in its steps' docstrings,
checked exhaustively by tests/test_photometric.py).

numba is imported here, and this module is imported only when an effect is built, so
commands that draw no image do not pay for it. Kernels are cached on disk
(``cache=True``): the first use on a machine compiles them (seconds), later processes
load them.
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import literally, njit, types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = [
    "red_objects",
    "marked_vehicle",
    "trees",
    "bridges",
    "photometric",
    "photometric_vbmi",
    "VBMI",
    "sensor_noise",
    "sensor_noise_lut",
]

_F0 = np.float32(0.0)
_F1 = np.float32(1.0)
_HALF = np.float32(0.5)
_F255 = np.float32(255.0)
_INV256 = np.float32(1.0 / 256.0)
_INV255 = np.float32(1.0 / 255.0)
_CH = 64  # bytes per vectorized step of the whole-image loops


@njit(cache=True, nogil=True, inline="always")
def _rows3(im, r0, c0, a3, e3, has_extra, col3, d3, lo, hi):  # pragma: no cover - compiled
    """The blend of :func:`_stamp3` on an in-image window at ``(r0, c0)``, row by row.

    Each row's ``3 P`` bytes are one contiguous, vectorizable loop: the coverage is already
    spread over the channels (``a3, e3 (P, 3 P)``) and the colours are ``3 P`` patterns.
    """
    w = im.shape[1]
    p = a3.shape[0]
    n3 = 3 * p
    flat = im.reshape(im.shape[0] * w * 3)
    for y in range(p):
        base = ((r0 + y) * w + c0) * 3
        row = flat[base:base + n3]
        ar = a3[y]
        if has_extra:
            er = e3[y]
            for k in range(n3):
                v = np.float32(row[k])
                v = v + ar[k] * (col3[k] - v)
                v = v + np.float32(np.float64(er[k]) * d3[k])
                row[k] = np.uint8(np.int32(min(max(v, lo), hi) + _HALF))
        else:
            for k in range(n3):
                v = np.float32(row[k])
                v = v + ar[k] * (col3[k] - v)
                row[k] = np.uint8(np.int32(min(max(v, lo), hi) + _HALF))


@njit(cache=True, nogil=True, inline="always")
def _stamp3(im, row0, col0, a3, e3, has_extra, colour, diff, lo, hi, ta, te, col3, d3):  # pragma: no cover - compiled
    """:func:`percopt_cli.imaging.effects.stamp` of one patch with top-left ``(row0, col0)``, in float32 as stamp.

    ``x <- clip(x + a (col - x) + f32(e diff), lo, hi)``, rounded, with the coverage spread
    over the channels: ``a3, e3 (P, 3 P)``, each value three times (banks are built so once).
    As stamp, the window is moved inside the image (``clip(row0, 0, H - P)``) and every
    window pixel is blended (those with zero coverage are only clipped); a patch cut by the
    border is first re-read from the moved origin into the work arrays ``ta, te`` (zeros
    outside). ``col3, d3`` are work arrays for the colour patterns (all at least ``3 P`` wide).
    """
    h, w = im.shape[0], im.shape[1]
    p = a3.shape[0]
    n3 = 3 * p
    r0 = min(max(row0, 0), h - p)
    c0 = min(max(col0, 0), w - p)
    dr = r0 - row0
    dk = 3 * (c0 - col0)
    for k in range(n3):
        col3[k] = colour[k % 3]
        d3[k] = diff[k % 3]
    if dr == 0 and dk == 0:
        _rows3(im, r0, c0, a3, e3, has_extra, col3, d3, lo, hi)
        return
    sa = ta[:p, :n3]
    se = te[:p, :n3]
    for y in range(p):
        sy = y + dr
        for k in range(n3):
            sk = k + dk
            if sy >= 0 and sy < p and sk >= 0 and sk < n3:
                sa[y, k] = a3[sy, sk]
                se[y, k] = e3[sy, sk]
            else:
                sa[y, k] = _F0
                se[y, k] = _F0
    _rows3(im, r0, c0, sa, se, has_extra, col3, d3, lo, hi)


@intrinsic
def _prefetch1(typingctx, a, off):
    """Prefetch the cache line of ``a[off]`` (1-D; a hint: no effect on any value)."""
    sig = types.void(a, off)

    def codegen(context, builder, signature, args):
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]),
                                            "llvm.prefetch.p0")
        data = context.make_array(signature.args[0])(context, builder, args[0]).data
        ptr = builder.bitcast(builder.gep(data, [args[1]]), i8p)
        builder.call(fn, [ptr, ir.Constant(i32, 1), ir.Constant(i32, 3), ir.Constant(i32, 1)])
        return context.get_dummy_value()

    return sig, codegen


@njit(cache=True, nogil=True, inline="always")
def _prefetch_window(flat, img, h, w, row0, col0, p):  # pragma: no cover - compiled
    """Prefetch the ``p x p`` pixel window at ``(row0, col0)`` of image ``img`` (moved inside it, as stamp)."""
    r0 = min(max(row0, 0), h - p)
    c0 = min(max(col0, 0), w - p)
    for y in range(p):
        o = ((img * h + r0 + y) * w + c0) * 3
        _prefetch1(flat, o)
        _prefetch1(flat, o + 3 * p - 1)


@njit(cache=True, nogil=True)
def red_objects(images, img, kind, row0, col0, ai, colour, diff, cars, roofs, ridges, brakes,
                lo, hi):  # pragma: no cover - compiled
    """Stamp the red objects of a block, in list order (image by image, each image's objects in order).

    Parameters
    ----------
    images : (n, H, W, 3) uint8, in place.
    img : (m,) image of each object; kind : (m,) 0 red car, 1 roof, 2 dark car with brake lights.
    row0, col0 : (m,) int64 top-left pixel of each object's patch; ai : (m,) heading bin.
    colour : (m, 3) float32 body colour; diff : (m, 3) float64 ridge / light colour minus the
        body's (roofs and brake lights).
    cars, ridges / roofs, brakes : coverage banks ``(A, P, 3 P)`` float32, each value spread
        over the three channels (cars and brakes share a size).
    lo, hi : float32 clip range.
    """
    pmax = max(cars.shape[1], roofs.shape[1])
    ta = np.empty((pmax, 3 * pmax), np.float32)
    te = np.empty((pmax, 3 * pmax), np.float32)
    col3 = np.empty(3 * pmax, np.float32)
    d3 = np.empty(3 * pmax, np.float64)
    h, w = images.shape[1], images.shape[2]
    flat = images.reshape(images.size)
    m = img.shape[0]
    for j in range(m):
        if j + 1 < m:  # the next object's window, from memory while this one is drawn
            _prefetch_window(flat, img[j + 1], h, w, row0[j + 1], col0[j + 1],
                             roofs.shape[1] if kind[j + 1] == 1 else cars.shape[1])
        im = images[img[j]]
        b = ai[j]
        kd = kind[j]
        if kd == 0:
            _stamp3(im, row0[j], col0[j], cars[b], cars[b], False, colour[j], diff[j], lo, hi, ta, te, col3, d3)
        elif kd == 1:
            _stamp3(im, row0[j], col0[j], roofs[b], ridges[b], True, colour[j], diff[j], lo, hi, ta, te, col3, d3)
        else:
            _stamp3(im, row0[j], col0[j], cars[b], brakes[b], True, colour[j], diff[j], lo, hi, ta, te, col3, d3)


@njit(cache=True, nogil=True, inline="always")
def _splat(buf, table, q, na, kmin, pu, pv, ai, org_r, org_c):  # pragma: no cover - compiled
    """``buf += SquareCoverage.lookup`` at the centre ``(pu, pv)``, placed relative to ``(org_r, org_c)``."""
    p = table.shape[1]
    iu = np.floor(pu)
    iv = np.floor(pv)
    fu = (pu - iu) * q
    fv = (pv - iv) * q
    qu = min(np.int64(fu), q - 1)
    qv = min(np.int64(fv), q - 1)
    wu = np.float32(fu - qu)
    wv = np.float32(fv - qv)
    owu = _F1 - wu
    owv = _F1 - wv
    base = (qu * (q + 1) + qv) * na + ai
    du = (q + 1) * na
    dv = na
    t00 = table[base]
    t01 = table[base + dv]
    t10 = table[base + du]
    t11 = table[base + du + dv]
    # the patch's origin in buf is in [1, 2 pad - 1] (pad >= ceil(max smear / 2) + 1, the tap
    # within half a smear of the centre): unsigned indices, so numba adds no negative-index
    # wraparound to each access
    orr = np.uint64(np.int64(iv) + kmin - org_r)
    occ = np.uint64(np.int64(iu) + kmin - org_c)
    for y in range(p):
        for x in range(p):
            v = (t00[y, x] * owv + t01[y, x] * wv) * owu + (t10[y, x] * owv + t11[y, x] * wv) * wu
            buf[orr + np.uint64(y), occ + np.uint64(x)] += v


@njit(cache=True, nogil=True)
def marked_vehicle(images, pixels, d, length, ai, ts, scale, body, q, na, kmin, pad, mark, mkmin, mpad, has_mark,
                   mdr, mdc, red, diff, lo, hi):  # pragma: no cover - compiled
    """The vehicle of :class:`percopt_cli.imaging.effects.MarkedVehicle`: smeared body and roof mark, blended.

    Per image: the body coverage summed over the taps ``pixels + (t L) d`` (``t`` in
    ``ts``) and times ``scale`` (= 1 / taps), likewise the mark (its own table, origin
    ``(mdr, mdc)`` from the body's), then the stamp ``x + A_body (red - x) + f32(A_mark diff)``.

    Parameters
    ----------
    pixels, d : (n, 2) float64 centre and heading direction ``(cos theta, -sin theta)``;
    length : (n,) smear length; ai : (n,) heading bin; ts : (T,) tap offsets.
    body, mark : coverage tables ``(rows, P, P)`` float32 (``SquareCoverage.table``), with the
        shared ``q`` (offsets) and ``na`` (headings), their ``kmin`` and pads.
    red : (n, 3) float32 colour; diff : (n, 3) float64 white minus red.
    """
    n = images.shape[0]
    pb = body.shape[1]
    big = pb + 2 * pad
    pm = mark.shape[1]
    bigm = pm + 2 * mpad
    buf = np.zeros((big, big), np.float32)
    mbuf = np.zeros((bigm, bigm), np.float32)
    al = np.zeros((big, 3 * big), np.float32)  # the coverage spread over the channels
    xl = np.zeros((big, 3 * big), np.float32)
    ta = np.empty((big, 3 * big), np.float32)
    te = np.empty((big, 3 * big), np.float32)
    col3 = np.empty(3 * big, np.float32)
    d3 = np.empty(3 * big, np.float64)
    h, w = images.shape[1], images.shape[2]
    flat = images.reshape(images.size)
    for i in range(n):
        pu0 = pixels[i, 0]
        pv0 = pixels[i, 1]
        row0 = np.int64(np.floor(pv0)) + kmin - pad
        col0 = np.int64(np.floor(pu0)) + kmin - pad
        if i + 1 < n:  # the next image's window, from memory while this one is drawn
            _prefetch_window(flat, i + 1, h, w, np.int64(np.floor(pixels[i + 1, 1])) + kmin - pad,
                             np.int64(np.floor(pixels[i + 1, 0])) + kmin - pad, big)
        buf[:, :] = _F0
        for t in ts:
            s = t * length[i]
            _splat(buf, body, q, na, kmin, pu0 + s * d[i, 0], pv0 + s * d[i, 1], ai[i], row0, col0)
        for y in range(big):
            for x in range(big):
                v = buf[y, x] * scale
                al[y, 3 * x] = v
                al[y, 3 * x + 1] = v
                al[y, 3 * x + 2] = v
        if has_mark:
            mrow0 = np.int64(np.floor(pv0)) + mkmin - mpad
            mcol0 = np.int64(np.floor(pu0)) + mkmin - mpad
            mbuf[:, :] = _F0
            for t in ts:
                s = t * length[i]
                _splat(mbuf, mark, q, na, mkmin, pu0 + s * d[i, 0], pv0 + s * d[i, 1], ai[i], mrow0, mcol0)
            for y in range(big):
                sy = y - mdr
                for x in range(big):
                    sx = x - mdc
                    v = _F0
                    if sy >= 0 and sy < bigm and sx >= 0 and sx < bigm:
                        v = mbuf[sy, sx] * scale
                    xl[y, 3 * x] = v
                    xl[y, 3 * x + 1] = v
                    xl[y, 3 * x + 2] = v
        _stamp3(images[i], row0, col0, al, xl, has_mark, red[i], diff[i], lo, hi, ta, te, col3, d3)


@njit(cache=True, nogil=True)
def trees(images, img, row0, col0, bank, bi, ri, tex, jit, fac, lo, hi, lo64, hi64):  # pragma: no cover - compiled
    """Tree canopies of :class:`percopt_cli.imaging.effects.Occlusion`: stamps with a per-pixel colour.

    The colour of patch pixel ``(y, x)`` is ``f32(clip(jit + f64(tex[ri, y, x]) fac, lo, hi))``
    (leaf texture over the jittered canopy colour), shifted with the coverage where the
    window is moved inside the image, as stamp does.

    Parameters
    ----------
    img, row0, col0 : (m,) image and top-left pixel of each canopy; bank : (K, P, P) float32
    coverages, bi : (m,) the one of each canopy; ri : (m,) its texture in tex (R, P, P) float32;
    jit : (m, 3) float64 canopy colour; fac : (m,) float64 texture strength; lo, hi (float32)
    and lo64, hi64 (float64): the clip range.
    """
    h, w = images.shape[1], images.shape[2]
    m = img.shape[0]
    p = bank.shape[1]
    for j in range(m):
        im = images[img[j]]
        r0 = min(max(row0[j], 0), h - p)
        c0 = min(max(col0[j], 0), w - p)
        al = bank[bi[j]]
        tx = tex[ri[j]]
        f = fac[j]
        for y in range(p):
            sy = r0 + y - row0[j]
            for x in range(p):
                sx = c0 + x - col0[j]
                inside = sy >= 0 and sy < p and sx >= 0 and sx < p
                a = _F0
                t = 0.0
                if inside:
                    a = al[sy, sx]
                    t = np.float64(tx[sy, sx]) * f
                for ch in range(3):
                    col = _F0
                    if inside:
                        col = np.float32(min(max(jit[j, ch] + t, lo64), hi64))
                    v = np.float32(im[r0 + y, c0 + x, ch])
                    v = v + a * (col - v)
                    v = min(max(v, lo), hi)
                    im[r0 + y, c0 + x, ch] = np.uint8(v + _HALF)


@njit(cache=True, nogil=True)
def bridges(images, img, cu, cv, n0, n1, half, conc, rail, lo, hi):  # pragma: no cover - compiled
    """Bridges of :class:`percopt_cli.imaging.effects.Occlusion`: a band across the whole image with dark rails.

    Per pixel ``d = (u - cu) n0 + (v - cv) n1`` (float64), coverage ``clip(f32(half + 0.5) -
    |d|, 0, 1)``, rail weight ``clip(|d| - f32(half - 1) + 0.5, 0, 1)``, colour ``f32(conc + rail
    (rail_colour - conc))`` and ``x <- f32(x + alpha f32(col - x))``, clipped and rounded: numpy's
    promotions of the float32 grid and float64 geometry, operation for operation. Where the
    coverage is zero this leaves ``x`` clipped to ``[lo, hi]``, so per row only the pixels
    within a pixel of the band (``|d| < half + 0.5``, an interval of ``u``) are computed.

    Parameters
    ----------
    img : (m,) images; cu, cv, n0, n1 : (m,) float64 band centre and normal; half : (m,) float32
    half width; conc, rail : (m, 3) float64 jittered colours; lo, hi : float32.
    """
    h, w = images.shape[1], images.shape[2]
    lo8 = np.uint8(np.int32(lo))
    hi8 = np.uint8(np.int32(hi))
    a3 = np.empty(3 * w)  # per byte of a row: coverage, rail weight, concrete colour, rail - concrete
    r3 = np.empty(3 * w)
    c3 = np.empty(3 * w)
    d3 = np.empty(3 * w)
    for j in range(img.shape[0]):
        im = images[img[j]]
        for k in range(3 * w):
            c3[k] = conc[j, k % 3]
            d3[k] = rail[j, k % 3] - conc[j, k % 3]
        hp = np.float64(half[j] + _HALF)
        hr = np.float64(half[j] - _F1)
        clip = lo8 > 0 or hi8 < 255
        for y in range(h):
            dv = (np.float64(np.float32(y)) - cv[j]) * n1[j]
            # |d| < hp on an interval of u (the band's row), widened by 2 px against rounding
            if abs(n0[j]) > 1e-9:
                ua = cu[j] + (-hp - dv) / n0[j]
                ub = cu[j] + (hp - dv) / n0[j]
                x0 = min(max(int(np.floor(min(ua, ub))) - 2, 0), w)
                x1 = max(min(int(np.ceil(max(ua, ub))) + 3, w), x0)
            elif abs(dv) < hp + 1e-6:
                x0, x1 = 0, w
            else:
                x0, x1 = 0, 0
            if clip:  # off the band: only clipped
                row = im[y].reshape(w * 3)
                left = row[:3 * x0]
                for q in range(left.shape[0]):
                    left[q] = min(max(left[q], lo8), hi8)
                right = row[3 * x1:]
                for q in range(right.shape[0]):
                    right[q] = min(max(right[q], lo8), hi8)
            # per pixel of [x0, x1) its coverage and rail weight, spread over the channels; then the
            # blend byte by byte over the row's 3 (x1 - x0) contiguous bytes (a vectorized loop)
            for x in range(x0, x1):
                dd = (np.float64(np.float32(x)) - cu[j]) * n0[j] + dv
                ad = abs(dd)
                a = min(max(hp - ad, 0.0), 1.0)
                rl = min(max(ad - hr + 0.5, 0.0), 1.0)
                k = 3 * (x - x0)
                for ch in range(3):
                    a3[k + ch] = a
                    r3[k + ch] = rl
            band = im[y].reshape(w * 3)[3 * x0:3 * x1]
            for k in range(band.shape[0]):
                col = np.float32(c3[k] + r3[k] * d3[k])
                xv = np.float32(band[k])
                xv = np.float32(np.float64(xv) + a3[k] * np.float64(col - xv))
                xv = min(max(xv, lo), hi)
                band[k] = np.uint8(xv + _HALF)


@njit(cache=True, nogil=True, inline="always")
def _noise_px(v, f, zp, zn):  # pragma: no cover - compiled
    """One sample of :func:`sensor_noise`: float32 grey ``v``, ``f = 16 sigma``, noise parts ``zp, zn``."""
    up = np.rint(f * np.float32(zp) * _INV256)
    dn = np.rint(f * np.float32(zn) * _INV256)
    y = min(v + up, _F255)
    return np.uint8(np.int32(max(y - dn, _F0)))


@njit(cache=True, nogil=True)
def sensor_noise(images, pos, neg, offset, a2, b):  # pragma: no cover - compiled
    """``x <- sat(sat(x + round(s zp / 256)) - round(s zn / 256))`` in place, ``s = min(rint(sqrt(a2 + b x)), 255)``.

    The five saturating uint8 OpenCV passes of the old implementation in one loop (round
    half to even, as OpenCV's; ``s zp / 256`` is exact in float32). ``s`` is ``16 sigma(x)``
    computed in float32 with ``a2 = 256 read^2``, ``b = 256 shot`` (exact scalings): the
    caller checks it equals the float64 table for all 256 grey levels, else calls
    :func:`sensor_noise_lut`. images : (n, B) uint8; pos, neg : the noise bank's parts
    (uint8, image ``i`` reads from ``offset[i]``).
    """
    n, nb = images.shape
    full = nb - nb % _CH
    for i in range(n):
        x = images[i]
        o = offset[i]
        for s in range(0, full, _CH):
            xs = x[s:s + _CH]
            zp = pos[o + s:o + s + _CH]
            zn = neg[o + s:o + s + _CH]
            for j in range(_CH):
                v = np.float32(xs[j])
                f = min(np.rint(np.sqrt(a2 + b * v)), _F255)
                xs[j] = _noise_px(v, f, zp[j], zn[j])
        for j in range(full, nb):
            v = np.float32(x[j])
            f = min(np.rint(np.sqrt(a2 + b * v)), _F255)
            x[j] = _noise_px(v, f, pos[o + j], neg[o + j])


@njit(cache=True, nogil=True)
def sensor_noise_lut(images, pos, neg, offset, lut):  # pragma: no cover - compiled
    """:func:`sensor_noise` with ``s = lut[x]`` (float32 table ``(256,)``): exact for any table, slower."""
    n, nb = images.shape
    for i in range(n):
        x = images[i]
        o = offset[i]
        for j in range(nb):
            v = x[j]
            x[j] = _noise_px(np.float32(v), lut[v], pos[o + j], neg[o + j])



_PC = 192  # bytes (64 RGB pixels) per chunk of the photometric pass: a multiple of 3 and of 64


@njit(cache=True, nogil=True)
def _light(x, m, nz, chan, g0, g1, g2, sh_lo, wb_lo, wb_hi, shade, clip, wb, noise):  # pragma: no cover - compiled
    """Shadows, white balance and the paper's noise on one image ``x`` (uint8, in place), in that order.

    ``shade``, ``clip``, ``wb`` and ``noise`` are compiled as constants (``literally``): each
    combination is its own vectorized loop, without branches. The image is taken ``_PC``
    bytes at a time; every intermediate is an integer in [0, 255], exact in float32, so
    this is each effect's uint8 formula applied in turn:

    * shade: ``x <- max(rint(f32(x) f32(m) / 255), lo)`` (``x m`` is exact and ``x m / 255``
      never a half: OpenCV's ``multiply(scale=1/255)``); clip: ``x <- max(x, lo)`` (the
      same for the all-255 mask, without reading it);
    * wb: ``x <- clip(rint(f32(x) g_c), lo, hi)``, ``c = chan[j]`` the channel (a uint8 index
      selecting one of three float32 scalars rather than a float32 array: LLVM then keeps
      the loop at the width of its byte streams, 16 lanes);
    * noise: ``x <- x + nz`` in uint8, wrapping (the paper's bank is two's-complement int8).
    """
    literally(shade)
    literally(clip)
    literally(wb)
    literally(noise)
    nb = x.shape[0]
    for s in range(0, nb, _PC):
        xs = x[s:s + _PC]
        ms = m[s:s + _PC]
        ns = nz[s:s + _PC]
        for j in range(xs.shape[0]):
            t = np.float32(xs[j])
            if shade:
                t = max(np.rint(t * np.float32(ms[j]) * _INV255), sh_lo)
            if clip:
                t = max(t, sh_lo)
            if wb:
                c = chan[j]
                g = g0 if c == 0 else (g1 if c == 1 else g2)
                t = min(max(np.rint(t * g), wb_lo), wb_hi)
            if noise:
                xs[j] = np.uint8(np.uint8(t) + ns[j])
            else:
                xs[j] = np.uint8(t)


@njit(cache=True, nogil=True)
def photometric(images,
                has_sh, masks, sh_k, sh_identity, sh_lo,
                has_wb, gains, wb_lo, wb_hi,
                has_noise, noise_bank, noise_off,
                has_sn, z8, sn_off, sn_a2, sn_b, sn_lut, sn_table):  # pragma: no cover - compiled
    """The per-pixel effects ``shadows -> white_balance -> noise -> sensor_noise``, image by image, in place.

    images : (n, B) uint8, RGB interleaved. Each image is read from memory once: its chunks
    of ``_PC`` bytes go through :func:`_light` (the stages among shadows, white balance and
    noise that are on for it), and then, while the image is in the L1 cache, the sensor
    noise pass. Per stage:

    * shadows (``has_sh``): mask ``masks[sh_k[i]]`` (``(K, B)`` uint8), ``sh_lo`` float32;
      the mask ``sh_identity`` (all 255) only clips (nothing when ``sh_lo`` is 0);
    * white balance (``has_wb``): ``gains[i]`` (float32 ``(n, 3)``), ``wb_lo, wb_hi`` float32;
    * noise (``has_noise``, render.py's paper noise): ``noise_bank[o:o + B]``, ``o = noise_off[i]``;
    * sensor noise (``has_sn``): ``x <- clip(x + rint(s z / 256), 0, 255)``, ``z = z8[o + k]``
      (``16 z``, int8), ``o = sn_off[i]``, ``s = 16 sigma(x) = min(rint(sqrt(a2 + b x)),
      255)`` in float32, or ``sn_lut[x]`` (float32 ``(256,)``) when ``sn_table`` (the
      caller found the float32 formula off the float64 table at some grey level). ``s z /
      256`` is exact and rounding half to even odd-symmetric, so this equals the two
      saturating steps of :func:`sensor_noise` on the bank's positive and negative parts.

    The images are visited in the order of ``sn_off`` (with sensor noise): neighbouring
    windows of its bank overlap, so the bank comes from the cache. Each effect alone is this
    kernel with its flag only (percopt_cli.imaging.effects); the renderer calls it once for a run of
    consecutive ones, so the image is loaded and stored once instead of once per effect.
    """
    n, nb = images.shape
    chan = np.empty(_PC, np.uint8)
    for c in range(_PC):
        chan[c] = c % 3
    lo8 = np.uint8(np.int32(sh_lo))
    # Images in the order of their sensor-noise windows: consecutive windows of the 2 MB bank
    # then overlap (682 windows of 12 kB per block), so the bank is read from the cache, not
    # from memory (every image is independent: the order changes no byte).
    order = np.argsort(sn_off) if has_sn else np.arange(n)
    for i in order:
        x = images[i]
        shade = has_sh and sh_k[i] != sh_identity
        clip = has_sh and not shade and lo8 > 0  # the identity mask: only the clip
        m = masks[sh_k[i] if shade else 0]  # (absent stages: whatever rows the caller passed; not read)
        g0 = gains[i, 0] if has_wb else _F1
        g1 = gains[i, 1] if has_wb else _F1
        g2 = gains[i, 2] if has_wb else _F1
        o = noise_off[i] if has_noise else 0
        nz = noise_bank[o:o + nb]
        # one compiled loop per combination of stages (constants in _light); 0: no stage
        code = (4 if shade else (8 if clip else 0)) + (2 if has_wb else 0) + (1 if has_noise else 0)
        if code == 7:
            _light(x, m, nz, chan, g0, g1, g2, sh_lo, wb_lo, wb_hi, True, False, True, True)
        elif code == 11:
            _light(x, m, nz, chan, g0, g1, g2, sh_lo, wb_lo, wb_hi, False, True, True, True)
        elif code == 3:
            _light(x, m, nz, chan, g0, g1, g2, sh_lo, wb_lo, wb_hi, False, False, True, True)
        elif code == 6:
            _light(x, m, nz, chan, g0, g1, g2, sh_lo, wb_lo, wb_hi, True, False, True, False)
        elif code == 10:
            _light(x, m, nz, chan, g0, g1, g2, sh_lo, wb_lo, wb_hi, False, True, True, False)
        elif code == 2:
            _light(x, m, nz, chan, g0, g1, g2, sh_lo, wb_lo, wb_hi, False, False, True, False)
        elif code == 5:
            _light(x, m, nz, chan, g0, g1, g2, sh_lo, wb_lo, wb_hi, True, False, False, True)
        elif code == 9:
            _light(x, m, nz, chan, g0, g1, g2, sh_lo, wb_lo, wb_hi, False, True, False, True)
        elif code == 1:
            _light(x, m, nz, chan, g0, g1, g2, sh_lo, wb_lo, wb_hi, False, False, False, True)
        elif code == 4:
            _light(x, m, nz, chan, g0, g1, g2, sh_lo, wb_lo, wb_hi, True, False, False, False)
        elif code == 8:
            _light(x, m, nz, chan, g0, g1, g2, sh_lo, wb_lo, wb_hi, False, True, False, False)
        if has_sn:
            zs = z8[sn_off[i]:sn_off[i] + nb]
            if sn_table:
                for j in range(nb):
                    v = x[j]
                    y = np.int32(np.float32(v) + np.rint(sn_lut[v] * np.float32(zs[j]) * _INV256))
                    x[j] = np.uint8(min(max(y, 0), 255))
            else:
                for j in range(nb):
                    v = np.float32(x[j])
                    f = min(np.rint(np.sqrt(sn_a2 + sn_b * v)), _F255)
                    y = np.int32(v + np.rint(f * np.float32(zs[j]) * _INV256))  # an integer: exact
                    x[j] = np.uint8(min(max(y, 0), 255))


# --------------------------------------------------------------------------- the photometric pass on byte vectors
# The same pass as :func:`photometric`, in integer arithmetic on 64-byte vectors (AVX-512 VBMI:
# Intel Ice Lake and later, AMD Zen 4 and later). Every stage is a function of small integers,
# so it can be exact without float32: shadows and sensor noise become 16-bit integer formulas
# (equal to the float32 ones for every input, tests/test_photometric.py checks all of them),
# white balance and the sensor-noise sigma become 256-entry byte tables, looked up 64 bytes
# at a time with ``vpermi2b`` (two 128-entry lookups and a select on the index's top bit).
# The vector steps are written directly as LLVM IR (numba ``intrinsic``s below): numba would
# compute the integer steps in 64-bit lanes, and no compiler turns a byte table into
# ``vpermi2b``. Each step documents its formula; the scalar tail of :func:`photometric_vbmi`
# is the same formulas in plain code.

_V = 64  # bytes per vector
_I8 = ir.IntType(8)
_I16 = ir.IntType(16)
_I64 = ir.IntType(64)
_B = ir.VectorType(_I8, _V)  # 64 bytes
_W = ir.VectorType(_I16, _V // 2)  # the same 64 bytes as 32 little-endian 16-bit words


def _target_has(feature: str) -> bool:
    """Whether numba compiles for a CPU with ``feature`` (an LLVM feature name, e.g. ``avx512vbmi``)."""
    from numba.core.registry import cpu_target

    return "+" + feature in cpu_target.target_context.codegen().magic_tuple()[2].split(",")


VBMI = _target_has("avx512vbmi") and _target_has("avx512bw")
"""Whether :func:`photometric_vbmi` can be compiled here (else :func:`photometric` is used)."""


def _ir_ptr(context, builder, aryty, ary, off, vty):
    """``&ary[off]`` (a 1-D array) as a pointer to the vector type ``vty`` (loads and stores use align 1)."""
    data = context.make_array(aryty)(context, builder, ary).data
    return builder.bitcast(builder.gep(data, [off]), vty.as_pointer())


def _ir_splat(vty, value):
    """The constant vector of type ``vty`` with every element ``value``."""
    return ir.Constant(vty, [value] * vty.count)


def _ir_bsplat(builder, scalar):
    """A uint8 scalar broadcast to 64 bytes."""
    v = builder.insert_element(ir.Constant(_B, None), scalar, ir.Constant(ir.IntType(32), 0))
    return builder.shuffle_vector(v, ir.Constant(_B, None), ir.Constant(ir.VectorType(ir.IntType(32), _V), None))


def _ir_lookup(builder, idx, tab):
    """``tab[idx]`` per byte: ``idx`` 64 bytes, ``tab`` an ``i8*`` to 256 bytes. Two ``vpermi2b`` (each a
    lookup in 128 entries by the index's low 7 bits) and a select on the top bit."""
    fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_B, [_B, _B, _B]),
                                        "llvm.x86.avx512.vpermi2var.qi.512")
    q = [builder.load(builder.bitcast(builder.gep(tab, [ir.Constant(_I64, 64 * k)]), _B.as_pointer()), align=1)
         for k in range(4)]
    low = builder.call(fn, [q[0], idx, q[1]])
    high = builder.call(fn, [q[2], idx, q[3]])
    return builder.select(builder.icmp_signed("<", idx, ir.Constant(_B, None)), high, low)


def _ir_split(builder, b):
    """The 64 bytes ``b`` as two ``(32,)`` uint16 word vectors: the even bytes and the odd bytes."""
    w = builder.bitcast(b, _W)
    return builder.and_(w, _ir_splat(_W, 0xFF)), builder.lshr(w, _ir_splat(_W, 8))


def _ir_join(builder, even, odd):
    """The inverse of :func:`_ir_split` (the low byte of each word)."""
    w = builder.or_(builder.and_(even, _ir_splat(_W, 0xFF)), builder.shl(odd, _ir_splat(_W, 8)))
    return builder.bitcast(w, _B)


def _require_vbmi():
    if not VBMI:  # pragma: no cover - AVX-512 VBMI machines run the tests
        from numba.core.errors import TypingError

        raise TypingError("the byte-vector photometric steps need AVX-512 VBMI (use photometric)")


@intrinsic
def _shade3(typingctx, x, xo, m, mo, lo):
    """Shadows on the 192 bytes at ``x[xo:]`` (mask ``m[mo:]``), in place: ``x <- max((x m + 127) // 255, lo)``.

    ``x m + 127 <= 65152`` in 16-bit words, and ``(x m + 127) // 255`` is ``rint(x m / 255)``
    (``x m / 255`` is never a half: ``255`` is odd), the float32 ``rint(f32(x) f32(m) / 255)``
    of :func:`_light` at every ``(x, m)`` (checked exhaustively by the tests). LLVM turns the
    division by the constant into a multiply-high and a shift.
    """
    _require_vbmi()
    sig = types.void(x, xo, m, mo, lo)

    def codegen(context, builder, signature, args):
        xa, xoff, ma, moff, low = args
        lov = _ir_bsplat(builder, low)
        for k in range(3):
            off = ir.Constant(_I64, _V * k)
            px = _ir_ptr(context, builder, signature.args[0], xa, builder.add(xoff, off), _B)
            pm = _ir_ptr(context, builder, signature.args[2], ma, builder.add(moff, off), _B)
            q = []
            for xv, mv in zip(_ir_split(builder, builder.load(px, align=1)), _ir_split(builder, builder.load(pm, align=1))):
                v = builder.add(builder.mul(xv, mv), _ir_splat(_W, 127))
                q.append(builder.udiv(v, _ir_splat(_W, 255)))
            r = _ir_join(builder, *q)
            builder.store(builder.select(builder.icmp_unsigned("<", r, lov), lov, r), px, align=1)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _clip3(typingctx, x, xo, lo):
    """``x <- max(x, lo)`` on the 192 bytes at ``x[xo:]`` (the identity shadow mask)."""
    _require_vbmi()
    sig = types.void(x, xo, lo)

    def codegen(context, builder, signature, args):
        xa, xoff, low = args
        lov = _ir_bsplat(builder, low)
        for k in range(3):
            px = _ir_ptr(context, builder, signature.args[0], xa, builder.add(xoff, ir.Constant(_I64, _V * k)), _B)
            v = builder.load(px, align=1)
            builder.store(builder.select(builder.icmp_unsigned("<", v, lov), lov, v), px, align=1)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _balance3(typingctx, x, xo, tabs):
    """White balance on the 192 bytes (64 RGB pixels) at ``x[xo:]``: ``x[xo + i] <- tabs[256 (i % 3) + x[xo + i]]``.

    ``xo`` is a multiple of 192 from the image's start, so byte ``xo + i`` is of channel ``i % 3``.

    ``tabs (768,)`` uint8: each channel's table ``clip(rint(f32(t) g_c), lo, hi)``, ``t`` in
    [0, 255], built per image by :func:`photometric_vbmi` with :func:`_light`'s formula: the
    lookup is that formula. Per vector, the three channels' lookups and two selects by the
    (constant) channel of each byte.
    """
    _require_vbmi()
    sig = types.void(x, xo, tabs)

    def codegen(context, builder, signature, args):
        xa, xoff, ta = args
        tab = context.make_array(signature.args[2])(context, builder, ta).data
        chan = [builder.gep(tab, [ir.Constant(_I64, 256 * c)]) for c in range(3)]
        for k in range(3):
            px = _ir_ptr(context, builder, signature.args[0], xa, builder.add(xoff, ir.Constant(_I64, _V * k)), _B)
            v = builder.load(px, align=1)
            r0, r1, r2 = (_ir_lookup(builder, v, chan[c]) for c in range(3))
            c = [(_V * k + i) % 3 for i in range(_V)]
            r = builder.select(ir.Constant(ir.VectorType(ir.IntType(1), _V), [ci == 1 for ci in c]), r1, r0)
            r = builder.select(ir.Constant(ir.VectorType(ir.IntType(1), _V), [ci == 2 for ci in c]), r2, r)
            builder.store(r, px, align=1)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _add3(typingctx, x, xo, nz, no):
    """``x <- x + nz`` (uint8, wrapping: the paper noise) on the 192 bytes at ``x[xo:]``, ``nz[no:]``."""
    _require_vbmi()
    sig = types.void(x, xo, nz, no)

    def codegen(context, builder, signature, args):
        xa, xoff, na, noff = args
        for k in range(3):
            off = ir.Constant(_I64, _V * k)
            px = _ir_ptr(context, builder, signature.args[0], xa, builder.add(xoff, off), _B)
            pn = _ir_ptr(context, builder, signature.args[2], na, builder.add(noff, off), _B)
            builder.store(builder.add(builder.load(px, align=1), builder.load(pn, align=1)), px, align=1)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _sensor3(typingctx, x, xo, z, zo, sig16):
    """Sensor noise on the 192 bytes at ``x[xo:]``: ``x <- clip(x + rnd(s z / 256), 0, 255)``, ``s = sig16[x]``.

    ``z = z[zo + k]`` int8 (``16 z``), ``sig16 (256,)`` uint8 the ``16 sigma`` table. ``p = s z``
    is exact in a 16-bit word (``|p| <= 255 * 128``) and ``rnd(p / 256) = (p + 127 + ((p >> 8) &
    1)) >> 8`` (arithmetic shifts) is its rounding half to even: with ``p = 256 q + r``, ``0 <= r
    < 256``, it is ``q`` for ``r < 128``, ``q + 1`` for ``r > 128`` and ``q + (q & 1)`` for ``r =
    128``, as float32 ``rint(f32(s) f32(z) / 256)`` (all ``(s, z)`` are checked by the tests).
    The result ``-128 <= r <= 127`` is a signed byte; ``clip(x + r, 0, 255)`` is the signed
    saturating add of ``x - 128`` (``x ^ 0x80``) and ``r``, plus 128.
    """
    _require_vbmi()
    sig = types.void(x, xo, z, zo, sig16)

    def codegen(context, builder, signature, args):
        xa, xoff, za, zoff, sa = args
        stab = context.make_array(signature.args[4])(context, builder, sa).data
        sadd = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_B, [_B, _B]), "llvm.sadd.sat.v64i8")
        eight = _ir_splat(_W, 8)
        for k in range(3):
            off = ir.Constant(_I64, _V * k)
            px = _ir_ptr(context, builder, signature.args[0], xa, builder.add(xoff, off), _B)
            pz = _ir_ptr(context, builder, signature.args[2], za, builder.add(zoff, off), _W)
            v = builder.load(px, align=1)
            s_even, s_odd = _ir_split(builder, _ir_lookup(builder, v, stab))
            zw = builder.load(pz, align=1)
            z_even = builder.ashr(builder.shl(zw, eight), eight)  # the bytes sign-extended
            z_odd = builder.ashr(zw, eight)
            r = []
            for s_, z_ in ((s_even, z_even), (s_odd, z_odd)):
                p = builder.mul(s_, z_)
                t = builder.add(builder.add(p, _ir_splat(_W, 127)), builder.and_(builder.lshr(p, eight), _ir_splat(_W, 1)))
                r.append(builder.ashr(t, eight))
            flip = _ir_splat(_B, 0x80)
            y = builder.call(sadd, [builder.xor(v, flip), _ir_join(builder, *r)])
            builder.store(builder.xor(y, flip), px, align=1)
        return context.get_dummy_value()

    return sig, codegen


_P3 = 3 * _V  # bytes per step of photometric_vbmi: 64 RGB pixels, three vectors


@njit(cache=True, nogil=True)
def photometric_vbmi(images,
                     has_sh, masks, sh_k, sh_identity, sh_lo,
                     has_wb, gains, wb_lo, wb_hi,
                     has_noise, noise_bank, noise_off,
                     has_sn, z8, sn_off, sn_a2, sn_b, sn_lut, sn_table):  # pragma: no cover - compiled
    """:func:`photometric` (the same arguments and bytes) in integer arithmetic on 64-byte vectors (AVX-512 VBMI).

    Each image is taken 192 bytes (64 RGB pixels) at a time through the stages that are on
    (the vector steps above, each exact: see their docstrings); the last ``B % 192`` bytes go
    through the same formulas one at a time. Per stage:

    * shadows: ``max((x m + 127) // 255, lo)`` (:func:`_shade3`), or ``max(x, lo)`` for the
      identity mask, ``lo = sh_lo`` (an integer in [0, 255], as every clip bound here);
    * white balance: per image the three tables ``clip(rint(f32(t) g_c), wb_lo, wb_hi)`` of the
      256 grey levels, :func:`_light`'s float32 formula, looked up (:func:`_balance3`);
    * noise: the uint8 wrapping add;
    * sensor noise: the ``16 sigma`` table of the 256 grey levels (``sn_lut`` when ``sn_table``,
      else :func:`photometric`'s float32 formula, evaluated once per grey level: the same value
      per sample) and :func:`_sensor3`'s integer rounding.
    """
    n, nb = images.shape
    full = nb - nb % _P3
    lo8 = np.uint8(np.int32(sh_lo))
    sig16 = np.empty(256, np.uint8)
    for v in range(256):
        if sn_table:
            sig16[v] = np.uint8(sn_lut[v])
        else:
            sig16[v] = np.uint8(min(np.rint(np.sqrt(sn_a2 + sn_b * np.float32(v))), _F255))
    tabs = np.empty(768, np.uint8)
    order = np.argsort(sn_off) if has_sn else np.arange(n)  # see photometric: the bank from the cache
    for i in order:
        x = images[i]
        shade = has_sh and sh_k[i] != sh_identity
        clip = has_sh and not shade and lo8 > 0
        m = masks[sh_k[i] if shade else 0]
        if has_wb:
            for c in range(3):
                g = gains[i, c]
                for t in range(256):
                    tabs[256 * c + t] = np.uint8(min(max(np.rint(np.float32(t) * g), wb_lo), wb_hi))
        no = noise_off[i] if has_noise else 0
        zo = sn_off[i] if has_sn else 0
        for k in range(0, full, _P3):
            if shade:
                _shade3(x, k, m, k, lo8)
            elif clip:
                _clip3(x, k, lo8)
            if has_wb:
                _balance3(x, k, tabs)
            if has_noise:
                _add3(x, k, noise_bank, no + k)
            if has_sn:
                _sensor3(x, k, z8, zo + k, sig16)
        for k in range(full, nb):  # the same formulas, one byte at a time
            t = np.int64(x[k])
            if shade:
                t = max((t * np.int64(m[k]) + 127) // 255, np.int64(lo8))
            elif clip:
                t = max(t, np.int64(lo8))
            if has_wb:
                t = np.int64(tabs[256 * (k % 3) + t])
            if has_noise:
                t = (t + np.int64(noise_bank[no + k])) & 255
            if has_sn:
                p = np.int64(sig16[t]) * np.int64(z8[zo + k])
                t = min(max(t + ((p + 127 + ((p >> 8) & 1)) >> 8), 0), 255)
            x[k] = np.uint8(t)

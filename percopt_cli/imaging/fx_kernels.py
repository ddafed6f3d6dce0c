"""Compiled per-image loops of the ``realistic`` / ``hard`` effects of :mod:`percopt_cli.imaging.effects` (numba).

Each effect's pixel work for a block of images is one call here: a loop over the images
and, inside, over the pixels each one touches, in compiled code (``nogil``, no block-sized
temporary). The small per-object decisions (where a red car parks, which tree, which
shadow mask) stay in numpy in effects.py, on ``(n,)`` or ``(n, k)`` arrays; the kernels
only blend. Their arithmetic is numpy's on the same dtypes, operation for operation
(float32 blends with float32 constants, float64 where numpy promoted, round-half-even,
saturating uint8), so the images are the same bytes as the numpy implementation that
preceded them (tests/fx_reference.py, checked by tests/test_effects.py). No ``fastmath``
(it would let LLVM reorder or fuse the float operations) and no ``parallel``. Plain
numba loops throughout (``njit`` only), compiled by LLVM for whatever CPU runs them.

numba is imported here, and this module is imported only when an effect is built, so
commands that draw no image do not pay for it. Kernels are cached on disk
(``cache=True``): the first use on a machine compiles them (seconds), later processes
load them.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = [
    "red_objects",
    "marked_vehicle",
    "trees",
    "bridges",
    "photometric",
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
    """:func:`percopt_cli.effects.stamp` of one patch with top-left ``(row0, col0)``, in float32 as stamp.

    ``x <- clip(x + a (col - x) + f32(e diff), lo, hi)``, rounded, with the coverage spread
    over the channels: ``a3, e3 (P, 3 P)``, each value three times (banks are built so once).
    As stamp, the window is moved inside the image (``clip(row0, 0, H - P)``) and every
    window pixel is blended (those with zero coverage are only clipped); a patch cut by the
    border is first re-read from the moved origin into the work arrays ``ta, te`` (zeros
    outside). ``col3, d3`` are work arrays for the colour patterns (all at least ``3 P`` wide).

    Every call is an inlined copy, and every copy is compile time: ``marked_vehicle`` calls
    it once, ``red_objects`` twice (a red car, one colour, with ``has_extra`` a constant
    False; roofs and dark cars with True), and :func:`_rows3` is called on either window:
    both measured faster than one call decided at run time (docs/performance-gen-data.md).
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
    m = img.shape[0]
    for j in range(m):
        b = ai[j]
        kd = kind[j]
        if kd == 0:  # a red car: one colour (its own copy of the blend, without the second colour's term)
            _stamp3(images[img[j]], row0[j], col0[j], cars[b], cars[b], False, colour[j], diff[j], lo, hi,
                    ta, te, col3, d3)
        else:  # a roof with its ridge, or a dark car with its brake lights
            a3 = roofs[b] if kd == 1 else cars[b]
            e3 = ridges[b] if kd == 1 else brakes[b]
            _stamp3(images[img[j]], row0[j], col0[j], a3, e3, True, colour[j], diff[j], lo, hi, ta, te, col3, d3)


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
    big = body.shape[1] + 2 * pad
    bigm = mark.shape[1] + 2 * mpad
    buf = np.zeros((big, big), np.float32)
    mbuf = np.zeros((bigm, bigm), np.float32)
    al = np.zeros((big, 3 * big), np.float32)  # the coverage spread over the channels
    xl = np.zeros((big, 3 * big), np.float32)
    ta = np.empty((big, 3 * big), np.float32)
    te = np.empty((big, 3 * big), np.float32)
    col3 = np.empty(3 * big, np.float32)
    d3 = np.empty(3 * big, np.float64)
    for i in range(n):
        pu0 = pixels[i, 0]
        pv0 = pixels[i, 1]
        row0 = np.int64(np.floor(pv0)) + kmin - pad
        col0 = np.int64(np.floor(pu0)) + kmin - pad
        # the body's coverage into buf and spread into al, then the mark's into mbuf and xl (one
        # copy of the loops for both: each copy is compile time)
        for part in range(2 if has_mark else 1):
            if part == 0:
                tab, b, dst, km, sr, sc = body, buf, al, kmin, 0, 0
                org_r, org_c = row0, col0
            else:
                tab, b, dst, km, sr, sc = mark, mbuf, xl, mkmin, mdr, mdc
                org_r = np.int64(np.floor(pv0)) + mkmin - mpad
                org_c = np.int64(np.floor(pu0)) + mkmin - mpad
            nr, nc = b.shape[0], b.shape[1]
            for y in range(nr):
                for x in range(nc):
                    b[y, x] = _F0
            for t in ts:
                s = t * length[i]
                _splat(b, tab, q, na, km, pu0 + s * d[i, 0], pv0 + s * d[i, 1], ai[i], org_r, org_c)
            for y in range(big):  # buf[y - sr, x - sc] at (y, x) of the stamp's window, times scale
                sy = y - sr
                for x in range(big):
                    sx = x - sc
                    v = _F0
                    if sy >= 0 and sy < nr and sx >= 0 and sx < nc:
                        v = b[sy, sx] * scale
                    dst[y, 3 * x] = v
                    dst[y, 3 * x + 1] = v
                    dst[y, 3 * x + 2] = v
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


@njit(cache=True, nogil=True, inline="always")
def _light(x, m, nz, chan, g0, g1, g2, sh_lo, wb_lo, wb_hi, shade, clip, wb, noise):  # pragma: no cover - compiled
    """Shadows, white balance and the paper's noise on one image ``x`` (uint8, in place), in that order.

    Inlined where it is called, with ``shade``, ``clip``, ``wb`` and ``noise`` constants: each
    combination is its own vectorized loop, without branches (:func:`photometric` has two
    per set of stages). The image is taken ``_PC``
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
def photometric(images, order,
                masks, sh_k, sh_identity, sh_lo,
                gains, wb_lo, wb_hi,
                noise_bank, noise_off,
                z8, sn_off, sn_a2, sn_b, sn_lut, sn_table):  # pragma: no cover - compiled
    """The per-pixel effects ``shadows -> white_balance -> noise -> sensor_noise``, image by image, in place.

    images : (n, B) uint8, RGB interleaved, visited in the order ``order`` (a permutation of
    ``range(n)``). Each image is read from memory once: its chunks of ``_PC`` bytes go
    through :func:`_light` (the stages among shadows, white balance and noise that are on),
    and then, while the image is in the L1 cache, the sensor noise pass. A stage is off
    when its first array is ``None``. Per stage:

    * shadows (``masks``): mask ``masks[sh_k[i]]`` (``(K, B)`` uint8), ``sh_lo`` float32;
      the mask ``sh_identity`` (all 255) only clips (a no-op when ``sh_lo`` is below 1);
    * white balance (``gains``): ``gains[i]`` (float32 ``(n, 3)``), ``wb_lo, wb_hi`` float32;
    * noise (``noise_bank``, render.py's paper noise): ``noise_bank[o:o + B]``, ``o = noise_off[i]``;
    * sensor noise (``z8``): ``x <- clip(x + rint(s z / 256), 0, 255)``, ``z = z8[o + k]``
      (``16 z``, int8), ``o = sn_off[i]``, ``s = 16 sigma(x) = min(rint(sqrt(a2 + b x)),
      255)`` in float32, or ``sn_lut[x]`` (float32 ``(256,)``) when ``sn_table`` (the
      caller found the float32 formula off the float64 table at some grey level). ``s z /
      256`` is exact and rounding half to even odd-symmetric, so this equals the two
      saturating steps of :func:`sensor_noise` on the bank's positive and negative parts.

    numba compiles one specialization per set of stages (an array and ``None`` are
    different argument types; ``x is not None`` is then a constant and the branches of an
    absent stage are pruned), when it is first used, each with two :func:`_light` loops
    (shaded images; the others, only clipped, which is also the loop without shadows, its
    clip then a no-op) instead of the eleven of every combination. Each effect alone is
    this kernel with its stage only (percopt_cli.imaging.effects); the renderer calls it
    once for a run of consecutive ones, so the image is loaded and stored once instead of
    once per effect.
    """
    nb = images.shape[1]
    shadows = masks is not None
    balance = gains is not None
    noise = noise_bank is not None
    chan = np.empty(_PC, np.uint8)
    for c in range(_PC):
        chan[c] = c % 3
    # under the identity mask only the clip, and only where it can change a byte (x >= 0:
    # max(x, lo) is x for lo below 1)
    lo_clip = sh_lo if shadows and np.uint8(np.int32(sh_lo)) > 0 else _F0
    for i in order:
        x = images[i]
        m = x  # (the mask; any row of the right type where it is not read)
        shade = False
        if masks is not None:
            shade = sh_k[i] != sh_identity
            m = masks[sh_k[i] if shade else 0]
        g0, g1, g2 = _F1, _F1, _F1
        if gains is not None:
            g0, g1, g2 = gains[i, 0], gains[i, 1], gains[i, 2]
        nz = x[0:nb]  # (the noise window; likewise)
        if noise_bank is not None:
            o = noise_off[i]
            nz = noise_bank[o:o + nb]
        if shade:
            _light(x, m, nz, chan, g0, g1, g2, sh_lo, wb_lo, wb_hi, True, False, balance, noise)
        elif shadows or balance or noise:
            _light(x, m, nz, chan, g0, g1, g2, lo_clip, wb_lo, wb_hi, False, True, balance, noise)
        if z8 is not None:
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

"""Compiled per-image loops of the renderer's ``paper`` effects (numba, ``nogil``).

:mod:`percopt_cli.imaging.render` draws a block of images effect by effect; each effect's pixel work
is one call here over the whole block, looping over images and pixels in compiled code, so
there is no per-image Python and no block-sized temporary. The arithmetic is the same as
numpy's on the same dtypes (float32 blends, uint8 wrap-around additions), operation for
operation, so the images are the same bytes as the vectorized numpy formulation
(tests/test_kernels.py checks them against it).

numba is imported here, and this module is imported only when a renderer is built, so
commands that draw no image do not pay for it. Kernels are cached on disk
(``cache=True``): the first use on a machine compiles them (seconds), later processes load
them.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Loops index contiguous row views (``images[i]``, ``bank[o:o + B]``) and cast sums back to
# the element type explicitly: numba then emits vectorized uint8 loops (a plain
# ``dst[k] + bank[o + k]`` widens to int64 and runs ~20x slower).

__all__ = ["draw_fused"]


@njit(cache=True, nogil=True, inline="always")
def _write_row(dst, src, add, has_add):  # pragma: no cover - compiled
    """``dst[:] = src (+ add)`` (1-D uint8, contiguous, wrapping)."""
    if has_add:
        for k in range(dst.shape[0]):
            dst[k] = np.uint8(src[k] + add[k])
    else:
        for k in range(dst.shape[0]):
            dst[k] = src[k]


@njit(cache=True, nogil=True, inline="always")
def _blobs(u, k, palette, gain, offset, pu, pv, keepout, rmin, rmax, margin, h, w,
           row, col, radius, colour):  # pragma: no cover - compiled
    """One image's distractor blobs from its uniforms ``u`` (see ``render.Distractors.prepare``).

    Writes the drawn blobs, in order, into ``row, col, radius, colour`` and returns how many.
    float64 arithmetic as numpy's, then float32 for the radius and the colour.
    """
    npal = palette.shape[0]
    count = min(int(u[0] * (k + 1)), k)
    m = 0
    for j in range(count):
        cu = int(u[1 + 4 * j] * w)
        cv = int(u[2 + 4 * j] * h)
        if not np.hypot(cu - pu, cv - pv) > keepout:
            continue
        row[m] = cv
        col[m] = cu
        radius[m] = np.float32(rmin + (rmax - rmin) * u[3 + 4 * j])
        c = palette[min(int(u[4 + 4 * j] * npal), npal - 1)]
        for ch in range(3):
            x = gain * (c[ch] - 128.0) + 128.0 + offset
            colour[m, ch] = np.float32(min(max(x, margin), 255.0 - margin))
        m += 1
    return m


@njit(cache=True, nogil=True, inline="always")
def _discs(im, crow, ccol, radius, colour, dist, half, m0, m1):  # pragma: no cover - compiled
    """Discs ``m0:m1`` into one image ``im (H, W, 3)``: ``x += clip(radius + 0.5 - d, 0, 1) (colour - x)``.

    Disc ``m``: centre pixel ``(crow[m], ccol[m])``, ``radius[m]`` and ``colour[m] (3,)``
    (float32); ``dist (P, P)`` float32 distances of the patch pixels from its centre, ``P =
    2 half + 1``. float32 arithmetic, plus 0.5, truncated; discs in order; pixels outside
    the image are skipped.
    """
    h, w = im.shape[0], im.shape[1]
    p = dist.shape[0]
    one = np.float32(1.0)
    zero = np.float32(0.0)
    half_ = np.float32(0.5)
    for m in range(m0, m1):
        r5 = radius[m] + half_
        for a in range(p):
            y = crow[m] - half + a
            if y < 0 or y >= h:
                continue
            for b in range(p):
                x = ccol[m] - half + b
                if x < 0 or x >= w:
                    continue
                al = r5 - dist[a, b]
                if al <= zero:
                    continue  # x + 0 (c - x) + 0.5 truncates to x
                if al > one:
                    al = one
                for c in range(3):
                    v = np.float32(im[y, x, c])
                    v = v + al * (colour[m, c] - v)
                    v = v + half_
                    im[y, x, c] = np.uint8(v)


@njit(cache=True, nogil=True, inline="always")
def _coverage(im, table, b0, du, dv, u1, v1, r0, c0, colour):  # pragma: no cover - compiled
    """The vehicle into one image ``im (H, W, 3)``: coverage bilinear in the table, blended.

    ``table (T, P*P)`` float32 coverage maps; the image uses rows ``b0 + {0, dv, du, du +
    dv}`` with weights ``u1, v1`` (float32): ``alpha = (t00 (1 - v1) + t01 v1) (1 - u1) +
    (t10 (1 - v1) + t11 v1) u1``; the patch's top-left pixel is ``(r0, c0)``; ``colour (3,)``
    float32. ``x += alpha (colour - x)`` in float32, plus 0.5, truncated; pixels outside the
    image are skipped.
    """
    h, w = im.shape[0], im.shape[1]
    pp = table.shape[1]
    p = int(np.sqrt(pp) + 0.5)
    one = np.float32(1.0)
    half_ = np.float32(0.5)
    t00 = table[b0]
    t01 = table[b0 + dv]
    t10 = table[b0 + du]
    t11 = table[b0 + du + dv]
    u0 = one - u1
    v0 = one - v1
    for a in range(p):
        y = r0 + a
        if y < 0 or y >= h:
            continue
        for b in range(p):
            x = c0 + b
            if x < 0 or x >= w:
                continue
            k = a * p + b
            al = (t00[k] * v0 + t01[k] * v1) * u0 + (t10[k] * v0 + t11[k] * v1) * u1
            if al == 0:
                continue  # x + 0 (c - x) + 0.5 truncates to x
            for c in range(3):
                v = np.float32(im[y, x, c])
                v = v + al * (colour[c] - v)
                v = v + half_
                im[y, x, c] = np.uint8(v)

@njit(cache=True, nogil=True)
def draw_fused(images, scratch,
               has_bg, bank, level,
               has_discs, d_u, d_k, d_palette, d_gain, d_offset, d_pixels, d_keepout, d_rmin, d_rmax, d_margin,
               dist, half,
               has_vehicle, table, base, du, dv, wu, wv, row0, col0, colour,
               has_noise, noise_bank, noise_off):  # pragma: no cover - compiled
    """Draw a run of the fused effects image by image: background, discs, vehicle, noise.

    Each image is built in ``scratch (H, W, 3)`` (a few kB, in the core's L1 cache): its
    pre-jittered background row ``bank[level[i]]`` (``has_bg``; else the image as it is),
    its blobs (:func:`_blobs` from its uniforms ``d_u[i]``, drawn by :func:`_discs`), its
    vehicle (:func:`_coverage`),
    its noise (``+ noise_bank[o:o + B]`` in uint8, wrapping: the bank is two's complement
    int8), and then written once to ``images (n, H, W, 3)``. One pass over the output
    instead of one per effect.
    """
    n, h, w = images.shape[0], images.shape[1], images.shape[2]
    nb = h * w * 3
    flat = scratch.reshape(nb)
    k = max(d_k, 1)
    b_row = np.empty(k, np.int64)
    b_col = np.empty(k, np.int64)
    b_radius = np.empty(k, np.float32)
    b_colour = np.empty((k, 3), np.float32)
    rows = images.reshape(n, nb)
    for i in range(n):
        out = rows[i]
        if has_bg:
            src = bank[level[i]]
            for k in range(nb):
                flat[k] = src[k]
        else:
            for k in range(nb):
                flat[k] = out[k]
        if has_discs:
            m = _blobs(d_u[i], d_k, d_palette, d_gain[i], d_offset[i], d_pixels[i, 0], d_pixels[i, 1], d_keepout,
                       d_rmin, d_rmax, d_margin, h, w, b_row, b_col, b_radius, b_colour)
            _discs(scratch, b_row, b_col, b_radius, b_colour, dist, half, 0, m)
        if has_vehicle:
            _coverage(scratch, table, base[i], du, dv, wu[i], wv[i], row0[i], col0[i], colour[i])
        o = noise_off[i] if has_noise else 0
        _write_row(out, flat, noise_bank[o:o + nb], has_noise)

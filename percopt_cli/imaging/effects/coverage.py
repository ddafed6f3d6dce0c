"""Tent-filtered coverage of the vehicle's square: the table, its lookup, the motion-blurred smear."""

from __future__ import annotations

import functools
import math

import numpy as np


@functools.lru_cache(maxsize=8)
def coverage_table(side: float, offsets: int = 16, angles: int = 32) -> tuple[np.ndarray, int, int]:
    """The coverage table of :class:`SquareCoverage`: ``(table, k_min, patch)``, built once per process and size.

    ``table ((offsets + 1)^2 * angles, P, P)`` float32: row ``(qu (offsets + 1) + qv)
    angles + a`` is the square at the sub-pixel offset ``(qu, qv) / offsets`` and heading
    ``a`` of ``angles`` per quarter turn, its patch's top-left pixel ``k_min`` from the
    centre's pixel on each axis. The table is shared by every renderer of this process
    that asks for the same square (the vehicle's own table and the marked vehicle's body
    are one): read it, never write it. It is not flagged read-only, because numba types
    a read-only array apart and every kernel taking it would compile a second
    specialization.
    """
    e = side / math.sqrt(2.0) + 1.0
    k_min = -int(math.floor(e))
    p = 2 * int(math.floor(e)) + 2
    q, a = offsets, angles
    m = int(np.clip(round(side * 4), 8, 64))
    s = ((np.arange(m) + 0.5) / m - 0.5) * side
    sx, sy = (g.ravel() for g in np.meshgrid(s, s))
    phi = np.arange(a) * (0.5 * math.pi / a)
    c, sn = np.cos(phi)[:, None], np.sin(phi)[:, None]
    du = c * sx - sn * sy  # (A, M*M): u east, v south
    dv = -(sn * sx + c * sy)
    f = np.arange(q + 1) / q
    cfg = np.arange((q + 1) * a).reshape(q + 1, a, 1)
    w_pt = side * side / (m * m)
    acc = np.zeros(((q + 1) * (q + 1) * a, p * p))
    for iu in range(q + 1):  # one u offset at a time: a 17th of the memory of all at once, the same sums
        pu = np.broadcast_to((f[iu] - k_min) + du[None], (q + 1, a, m * m))  # (Q+1 [v], A, M*M) in patch coordinates
        pv = (f[:, None, None] - k_min) + dv[None]
        u0, v0 = np.floor(pu), np.floor(pv)
        wu, wv = pu - u0, pv - v0
        u0, v0 = u0.astype(np.int64), v0.astype(np.int64)
        part = np.zeros((q + 1) * a * p * p)
        for dy, wy in ((0, 1 - wv), (1, wv)):
            for dx, wx in ((0, 1 - wu), (1, wu)):
                bins = (cfg * p + (v0 + dy)) * p + (u0 + dx)
                part += np.bincount(bins.ravel(), (wx * wy).ravel() * w_pt, minlength=part.size)
        acc[iu * (q + 1) * a:(iu + 1) * (q + 1) * a] = part.reshape(-1, p * p)
    return np.clip(acc.reshape(-1, p, p), 0.0, 1.0).astype(np.float32), k_min, p


class SquareCoverage:
    """Tent-filtered coverage of a square of side ``side`` px, tabulated over sub-pixel offsets and headings.

    The same construction as the paper's vehicle (render.py): a grid of point masses
    filling the square, splatted bilinearly (the tent filter), so every coverage map has
    exactly the square's area and centroid. ``lookup`` is bilinear in the sub-pixel
    offset and nearest of ``angles`` per quarter turn in the heading.
    """

    def __init__(self, side: float, offsets: int = 16, angles: int = 32) -> None:
        self.side, self.q, self.a = float(side), int(offsets), int(angles)
        self.table, self.k_min, self.patch = coverage_table(self.side, self.q, self.a)

    def heading_bin(self, theta: np.ndarray) -> np.ndarray:
        """Nearest of the ``angles`` tabulated headings per quarter turn, ``(n,)`` int64."""
        ang = np.mod(np.asarray(theta, dtype=np.float64), 0.5 * math.pi) * (self.a / (0.5 * math.pi))
        return np.rint(ang).astype(np.int64) % self.a

    def lookup(self, pixels: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``alpha (n, P, P)`` and the patch origin ``row0, col0 (n,)`` for centres ``pixels (n, 2)``."""
        q = self.q
        u, v = pixels[:, 0], pixels[:, 1]
        iu, iv = np.floor(u), np.floor(v)
        fu, fv = (u - iu) * q, (v - iv) * q
        qu, qv = np.minimum(fu.astype(np.int64), q - 1), np.minimum(fv.astype(np.int64), q - 1)
        wu = (fu - qu).astype(np.float32)[:, None, None]
        wv = (fv - qv).astype(np.float32)[:, None, None]
        ai = self.heading_bin(theta)
        base = (qu * (q + 1) + qv) * self.a + ai
        t = self.table
        du, dv = (q + 1) * self.a, self.a
        alpha = (t[base] * (1 - wv) + t[base + dv] * wv) * (1 - wu) + (t[base + du] * (1 - wv) + t[base + du + dv] * wv) * wu
        return alpha, iv.astype(np.int64) + self.k_min, iu.astype(np.int64) + self.k_min


def smeared_coverage(cov: SquareCoverage, pixels: np.ndarray, theta: np.ndarray, length: np.ndarray,
                     taps: int = 5, pad: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coverage of the square averaged over ``taps`` positions along the heading (motion blur).

    ``alpha = (1/T) sum_j cov(x + t_j L d)``, ``t_j`` evenly spaced in ``[-1/2, 1/2]``, ``d =
    (cos theta, -sin theta)`` in pixels: a box smear of length ``L`` centred on the true
    position, so the smeared coverage keeps the square's area and centroid. Returns
    ``alpha (n, P + 2 pad, P + 2 pad)`` and its origin; ``pad >= ceil(max L / 2)``.
    """
    n = pixels.shape[0]
    p = cov.patch
    big = p + 2 * pad
    iu, iv = np.floor(pixels[:, 0]).astype(np.int64), np.floor(pixels[:, 1]).astype(np.int64)
    row0, col0 = iv + cov.k_min - pad, iu + cov.k_min - pad
    out = np.zeros(n * big * big, np.float32)
    d = np.stack([np.cos(theta), -np.sin(theta)], axis=-1)
    ts = [0.0] if taps <= 1 else list(np.linspace(-0.5, 0.5, taps))
    grid = (np.arange(p)[:, None] * big + np.arange(p)[None, :]).ravel()
    base = np.arange(n) * (big * big)
    for t in ts:
        a, r0, c0 = cov.lookup(pixels + (t * length)[:, None] * d, theta)
        idx = (base + (r0 - row0) * big + (c0 - col0))[:, None] + grid[None, :]
        out[idx] += a.reshape(n, -1)  # one tap: no index repeats
    out = out.reshape(n, big, big)
    out *= 1.0 / len(ts)
    return out, row0, col0

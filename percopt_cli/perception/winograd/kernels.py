"""The compiled loops of the Winograd network (numba): the stem, the transforms, the products, the body.

Each loop walks images and tiles and hands the vector work to :mod:`.vector`'s
intrinsics at byte addresses. Maps are NHWC float32 with a zero border of one pixel
(``(n, h + 2, w + 2, C)``), so a 6 x 6 input patch never needs a bounds test. Transformed
inputs ``V`` and products ``M`` are ``(36, T, C)``: position ``xi`` of the 6 x 6 transform,
tile ``t = (img h/4 + i) w/4 + j``, channel. ``T`` is rounded up to whole
:data:`~.vector.ROWS` blocks (rows past the slice's tiles are computed and never read).
Cached on disk like the renderer's kernels (``cache=True``, imaging/cache.py).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from percopt_cli.perception.winograd.vector import COLS, ROWS, gemm_block, input_tile, output_tile, output_tile_skip

__all__ = ["rows", "body"]


def rows(count: int) -> int:
    """``count`` rounded up to whole :data:`~.vector.ROWS` blocks."""
    return -(-count // ROWS) * ROWS


@njit(cache=True, nogil=True)
def _gemm(V, U, M, n_rows):  # pragma: no cover - compiled
    """``M[x, :n_rows] = V[x, :n_rows] @ U[x]`` for every ``x`` (``n_rows`` a multiple of 6)."""
    n_x, step, depth = V.shape
    width = U.shape[2]
    vb, ub, mb = V.ctypes.data, U.ctypes.data, M.ctypes.data
    for x in range(n_x):
        for t in range(0, n_rows, ROWS):
            for k in range(0, width, COLS):
                gemm_block(mb + 4 * ((x * step + t) * width + k), vb + 4 * (x * step + t) * depth,
                           ub + 4 * (x * depth * width + k), depth, depth, width, width)


@njit(cache=True, nogil=True)
def _transform_in(xp, V, n):  # pragma: no cover - compiled
    """The zero-padded maps ``xp[:n]`` ``(n, h + 2, w + 2, C)`` -> ``V (36, T, C)``, tile ``(img h/4 + i) w/4 + j``."""
    _, hp, wp, channels = xp.shape
    th, tw = (hp - 2) // 4, (wp - 2) // 4
    step = V.shape[1] * channels
    row = wp * channels
    xb, vb = xp.ctypes.data, V.ctypes.data
    for img in range(n):
        for i in range(th):
            for j in range(tw):
                t = (img * th + i) * tw + j
                input_tile(vb + 4 * t * channels, xb + 4 * ((img * hp + 4 * i) * row + 4 * j * channels),
                           channels, row, step)


@njit(cache=True, nogil=True)
def _transform_out(M, bias, out, res, n, skip):  # pragma: no cover - compiled
    """``M (36, T, K)`` -> the interior of ``out[:n]`` ``(n, h + 2, w + 2, K)``: ReLU of the sum, the bias (and ``res``)."""
    _, hp, wp, channels = out.shape
    th, tw = (hp - 2) // 4, (wp - 2) // 4
    step = M.shape[1] * channels
    row = wp * channels
    ob, mb, bb, rb = out.ctypes.data, M.ctypes.data, bias.ctypes.data, res.ctypes.data
    for img in range(n):
        for i in range(th):
            for j in range(tw):
                t = (img * th + i) * tw + j
                off = 4 * ((img * hp + 4 * i + 1) * row + (4 * j + 1) * channels)
                if skip:
                    output_tile_skip(ob + off, mb + 4 * t * channels, bb, rb + off, channels, step, row)
                else:
                    output_tile(ob + off, mb + 4 * t * channels, bb, rb + off, channels, step, row)


@njit(cache=True, nogil=True)
def _stem(images, stride, W, bias, P, Q, out, n):  # pragma: no cover - compiled
    """The patch stem: ``images[:n]`` uint8 ``(n, H, W 3)`` -> ReLU(patches @ W + bias) in ``out``'s interior."""
    _, hp, wp, channels = out.shape
    h, w = hp - 2, wp - 2
    span = 3 * stride
    for img in range(n):
        for py in range(h):
            for px in range(w):
                t = (img * h + py) * w + px
                for dy in range(stride):
                    src = images[img, py * stride + dy, px * span:(px + 1) * span]
                    for e in range(span):
                        P[0, t, dy * span + e] = src[e]
    _gemm(P, W, Q, -(-n * h * w // ROWS) * ROWS)  # rows(), compiled
    for img in range(n):
        for py in range(h):
            for px in range(w):
                q = Q[0, (img * h + py) * w + px]
                o = out[img, py + 1, px + 1]
                for k in range(channels):
                    o[k] = max(q[k] + bias[k], np.float32(0.0))


def body(images, stride, stem_w, stem_b, U, B, feats, P, Q, maps, V, M, n) -> None:
    """Stem and blocks for ``images[:n]``; the last block's features into ``feats[:n]`` ``(n, h, w, K)``.

    ``U (convolutions, 36, K, K)`` and ``B (convolutions, K)`` are the transformed kernels
    and the biases, two convolutions per block; ``P``, ``Q``, ``maps (2, slice, h + 2, w + 2, K)``,
    ``V``, ``M`` the slice's workspace (``net._Workspace``). A block's input is ``maps[0]``,
    its first convolution writes ``maps[1]``, its second adds the input and writes ``maps[0]``
    in place (each tile reads its own residual before it writes).

    Python calls the compiled loops (14 calls for two blocks, about 0.1 ms a slice): as one
    compiled function, LLVM optimized the inlined loops again, 5 s of compiling against 2.
    """
    _stem(images, stride, stem_w, stem_b, P, Q, maps[0], n)
    n_rows = rows(n * ((maps.shape[2] - 2) // 4) * ((maps.shape[3] - 2) // 4))
    for conv in range(U.shape[0]):
        _transform_in(maps[conv % 2], V, n)
        _gemm(V, U[conv], M, n_rows)
        _transform_out(M, B[conv], maps[1 - conv % 2], maps[0], n, conv % 2 == 1)
    feats[:n] = maps[0, :n, 1:-1, 1:-1]

"""The compiled code of the Winograd network: vector intrinsics in generic LLVM IR, and numba loops that call them.

**Vector code.** numba's loop vectorizer leaves these loops scalar: each iteration loads
and stores 36 arrays, more than LLVM will test for overlap at run time. So the inner work
is written with llvmlite's IR builder as numba intrinsics (``numba.extending.intrinsic``,
as imaging/codec.py's ``_transpose8``), on LLVM's generic ``<8 x float>`` vectors, which
LLVM lowers for the CPU it compiles for (two SSE registers, one AVX2 register, half an
AVX-512 one): one code path on every x86 CPU. The products' sums use ``llvm.fmuladd``,
one FMA instruction where the CPU has one; the transforms are plain IEEE additions and
products, in the order written.

- :func:`gemm_block`: a 6 x 16 block of ``M = V U`` in twelve vector accumulators, the
  register block of BLAS micro-kernels for 16 AVX2 registers.
- :func:`input_tile`: ``B^T d B`` of one 6 x 6 input patch, eight channels at a time
  (Lavin and Gray 2016, F(4x4, 3x3)).
- :func:`output_tile` / :func:`output_tile_skip`: ``A^T m A`` of one tile, plus the bias
  (and the residual), through a ReLU: a 4 x 4 block of the convolution's output.

Addresses are byte addresses (``ndarray.ctypes.data`` plus offsets), used through opaque
pointers with explicit load types as imaging's intrinsics are; strides are in elements.
Every channel count is a multiple of 8 and every strip of ``U`` 16 wide
(:func:`percopt_cli.perception.winograd.unsupported` checks the network). The intrinsics
live in this file, beside the loops: numba's cache is invalidated by a change of the
cached function's own file only (docs/architecture.md, "Compiled kernels").

**Loops.** Each walks images and tiles and hands the vector work to the intrinsics. Maps
are NHWC float32 with a zero border of one pixel (``(n, h + 2, w + 2, C)``), so a 6 x 6
input patch never needs a bounds test. Transformed inputs ``V`` and products ``M`` are
``(36, T, C)``: position ``xi`` of the 6 x 6 transform, tile ``t = (img h/4 + i) w/4 + j``,
channel. ``T`` is rounded up to whole :data:`ROWS` blocks (rows past the slice's tiles are
computed and never read). Cached on disk like the renderer's kernels (``cache=True``).
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

__all__ = ["LANES", "ROWS", "COLS", "gemm_block", "input_tile", "output_tile", "output_tile_skip", "rows", "body"]

LANES = 8
"""Floats per vector."""
ROWS, COLS = 6, 16
"""The block of ``M`` one :func:`gemm_block` call computes."""

_F32 = ir.FloatType()
_VEC = ir.VectorType(_F32, LANES)
_I64 = ir.IntType(64)


def _k(x: int) -> ir.Constant:
    return ir.Constant(_I64, x)


def _splat(x: float) -> ir.Constant:
    return ir.Constant(_VEC, [float(x)] * LANES)


def _at(builder, base, offset):
    """The address of element ``offset`` of the float array at byte address ``base`` (an opaque pointer)."""
    return builder.gep(builder.inttoptr(base, ir.PointerType()), [offset], source_etype=_F32)


def _load(builder, base, offset):
    """The ``<8 x float>`` at element ``offset`` of the float array at byte address ``base``."""
    return builder.load(_at(builder, base, offset), align=4, typ=_VEC)


def _store(builder, value, base, offset):
    builder.store(value, _at(builder, base, offset), align=4)


def _lin(builder, *terms):
    """``sum a_i * x_i`` of constant ``a_i`` and i64 values ``x_i`` (an element offset)."""
    total = _k(0)
    for a, x in terms:
        total = builder.add(total, builder.mul(_k(a), x))
    return total


class _Ops:
    """Vector arithmetic for the transforms' formulas."""

    def __init__(self, builder) -> None:
        self.b = builder

    def add(self, x, y):
        return self.b.fadd(x, y)

    def sub(self, x, y):
        return self.b.fsub(x, y)

    def mul(self, k: float, x):
        return self.b.fmul(_splat(k), x)


def _bt6(o: _Ops, d):
    """``B^T d`` of F(4, 3) (Lavin and Gray 2016, eq. 13's ``B``): six inputs, six outputs."""
    d0, d1, d2, d3, d4, d5 = d
    a, b = o.sub(d4, o.mul(4, d2)), o.sub(d3, o.mul(4, d1))
    c, e = o.sub(d4, d2), o.mul(2, o.sub(d3, d1))
    return [o.add(o.sub(o.mul(4, d0), o.mul(5, d2)), d4), o.add(a, b), o.sub(a, b), o.add(c, e), o.sub(c, e),
            o.add(o.sub(o.mul(4, d1), o.mul(5, d3)), d5)]


def _at6(o: _Ops, m):
    """``A^T m`` of F(4, 3): six inputs, four outputs."""
    m0, m1, m2, m3, m4, m5 = m
    a, b, c, d = o.add(m1, m2), o.sub(m1, m2), o.add(m3, m4), o.sub(m3, m4)
    return [o.add(o.add(m0, a), c), o.add(b, o.mul(2, d)), o.add(a, o.mul(4, c)), o.add(o.add(b, o.mul(8, d)), m5)]


def _loop(builder, count, step: int, carried=(), body=None):
    """``for (i = 0; i < count; i += step)``, ``body(i, values) -> values`` with loop-carried vectors.

    Returns the carried values after the loop (their initial values when ``count <= 0``).
    """
    pre = builder.block
    loop, done = builder.append_basic_block("loop"), builder.append_basic_block("done")
    builder.cbranch(builder.icmp_signed(">", count, _k(0)), loop, done)
    builder.position_at_end(loop)
    i = builder.phi(_I64)
    i.add_incoming(_k(0), pre)
    phis = [builder.phi(v.type) for v in carried]
    for phi, v in zip(phis, carried):
        phi.add_incoming(v, pre)
    new = body(i, phis)
    nxt = builder.add(i, _k(step))
    end = builder.block
    i.add_incoming(nxt, end)
    for phi, v in zip(phis, new):
        phi.add_incoming(v, end)
    builder.cbranch(builder.icmp_signed("<", nxt, count), loop, done)
    builder.position_at_end(done)
    out = []
    for v0, v1 in zip(carried, new):
        phi = builder.phi(v0.type)
        phi.add_incoming(v0, pre)
        phi.add_incoming(v1, end)
        out.append(phi)
    return out


_ADDR7 = types.void(*[types.intp] * 7)
_ADDR5 = types.void(*[types.intp] * 5)


@intrinsic
def gemm_block(typingctx, m, v, u, depth, ldv, ldu, ldm):
    """``M[r, 0:16] = sum_c V[r, c] U[c, 0:16]`` for ``r < 6``: at ``m + r ldm``, ``v + r ldv + c``, ``u + c ldu``."""

    def codegen(context, builder, signature, args):
        m, v, u, depth, ldv, ldu, ldm = args
        fma = builder.module.globals.get("llvm.fmuladd.v8f32") or ir.Function(
            builder.module, ir.FunctionType(_VEC, [_VEC] * 3), name="llvm.fmuladd.v8f32")
        undef = ir.Constant(_VEC, ir.Undefined)
        zeros = ir.Constant(ir.VectorType(ir.IntType(32), LANES), [0] * LANES)

        def body(c, acc):
            u0 = _load(builder, u, builder.mul(c, ldu))
            u1 = _load(builder, u, builder.add(builder.mul(c, ldu), _k(LANES)))
            out = []
            for r in range(ROWS):
                s = builder.load(_at(builder, v, builder.add(builder.mul(_k(r), ldv), c)), align=4, typ=_F32)
                b = builder.shuffle_vector(builder.insert_element(undef, s, ir.Constant(ir.IntType(32), 0)), undef, zeros)
                out += [builder.call(fma, [b, u0, acc[2 * r]]), builder.call(fma, [b, u1, acc[2 * r + 1]])]
            return out

        acc = _loop(builder, depth, 1, [_splat(0.0)] * (2 * ROWS), body)
        for r in range(ROWS):
            _store(builder, acc[2 * r], m, builder.mul(_k(r), ldm))
            _store(builder, acc[2 * r + 1], m, builder.add(builder.mul(_k(r), ldm), _k(LANES)))

    return _ADDR7, codegen


@intrinsic
def input_tile(typingctx, dst, src, channels, row, step):
    """``V[a b, c] = (B^T d B)[a, b]`` at ``dst + (6 a + b) step + c``, of ``d[r, s, c]`` at ``src + r row + s channels + c``."""

    def codegen(context, builder, signature, args):
        dst, src, channels, row, step = args
        o = _Ops(builder)

        def body(c, _):
            d = [[_load(builder, src, builder.add(_lin(builder, (r, row), (s, channels)), c)) for s in range(6)]
                 for r in range(6)]
            cols = [_bt6(o, [d[r][s] for r in range(6)]) for s in range(6)]  # cols[s][a]
            for a in range(6):
                for b, value in enumerate(_bt6(o, [cols[s][a] for s in range(6)])):
                    _store(builder, value, dst, builder.add(builder.mul(_k(6 * a + b), step), c))
            return []

        _loop(builder, channels, LANES, (), body)

    return _ADDR5, codegen


def _output_tile(skip: bool):
    def codegen(context, builder, signature, args):
        dst, src, bias, res, channels, step, row = args
        o = _Ops(builder)
        zero = _splat(0.0)

        def body(k, _):
            m = [_load(builder, src, builder.add(builder.mul(_k(ab), step), k)) for ab in range(36)]
            bk = _load(builder, bias, k)
            cols = [_at6(o, [m[6 * a + b] for a in range(6)]) for b in range(6)]  # cols[b][p]
            for p in range(4):
                for q, y in enumerate(_at6(o, [cols[b][p] for b in range(6)])):
                    off = builder.add(_lin(builder, (p, row), (q, channels)), k)
                    y = o.add(y, bk)
                    if skip:
                        y = o.add(y, _load(builder, res, off))
                    _store(builder, builder.select(builder.fcmp_ordered(">", y, zero), y, zero), dst, off)
            return []

        _loop(builder, channels, LANES, (), body)

    return codegen


@intrinsic
def output_tile(typingctx, dst, src, bias, res, channels, step, row):
    """``out[p, q, k] = relu((A^T m A)[p, q] + bias[k])`` at ``dst + p row + q channels + k``; ``m[a b, k]`` at ``src + (6 a + b) step + k``."""
    return _ADDR7, _output_tile(False)


@intrinsic
def output_tile_skip(typingctx, dst, src, bias, res, channels, step, row):
    """:func:`output_tile` with the residual at ``res`` (the same offsets as ``dst``) added before the ReLU."""
    return _ADDR7, _output_tile(True)


# --------------------------------------------------------------------------- loops


def rows(count: int) -> int:
    """``count`` rounded up to whole :data:`ROWS` blocks."""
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
def _stem(images, stride, W, bias, P, Q, out, n, n_rows):  # pragma: no cover - compiled
    """The patch stem: ``images[:n]`` uint8 ``(n, H, W 3)`` -> ReLU(patches @ W + bias) in ``out``'s interior.

    ``n_rows``: :func:`rows` of the ``n h w`` patches.
    """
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
    _gemm(P, W, Q, n_rows)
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
    h, w = maps.shape[2] - 2, maps.shape[3] - 2
    _stem(images, stride, stem_w, stem_b, P, Q, maps[0], n, rows(n * h * w))
    n_rows = rows(n * (h // 4) * (w // 4))
    for conv in range(U.shape[0]):
        _transform_in(maps[conv % 2], V, n)
        _gemm(V, U[conv], M, n_rows)
        _transform_out(M, B[conv], maps[1 - conv % 2], maps[0], n, conv % 2 == 1)
    feats[:n] = maps[0, :n, 1:-1, 1:-1]

"""Benchmark: the default network's 3x3 convolutions, the libraries' against the winograd backend's, one process.

Usage: python benchmarks/bench_winograd.py [--images 256] [--channels 32] [--side 16] [--convs 4] [--rounds 15]

The default network's body is four 3x3 convolutions of 32 channels on a 16 x 16 map
(each with a bias and a ReLU). On one thread, on the same random input and kernels, each
candidate computes a chain of ``--convs`` such convolutions for ``--images`` images in
interleaved rounds (medians; printed per convolution):

- torch (oneDNN) direct, channels_last and NCHW;
- NNPACK inside torch (``torch._nnpack_spatial_convolution``), where this torch has it;
- ONNX Runtime (one Conv + Relu node, one intra-op thread), where it is installed;
- percopt's winograd loops (perception/winograd/kernels.py) in slices of
  ``perception.winograd.SLICE`` images, on zero-bordered NHWC maps as the network keeps
  them (a slice's whole chain, then the next slice): input transform, products, output
  transform, each timed apart too, on one slice's buffers ``images / SLICE`` times.

Then the products alone: the intrinsic's 6 x 16 block against ``torch.bmm`` (MKL) and
``numpy.matmul`` on the same matrices, in GFLOP/s. Each result is checked against a
float64 direct convolution (max relative difference printed). Prints the CPU model and
the load average. Not a test: no assertion.
"""

from __future__ import annotations

import argparse
import io
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from percopt_cli.core.machine import cpu_model  # noqa: E402


def _load() -> str:
    return "load " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def _rounds(fns: dict, rounds: int) -> dict[str, float]:
    for fn in fns.values():
        fn()  # warm-up (and compile)
    samples: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            samples[name].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in samples.items()}


def _onnx_conv(w, b, side: int, convs: int):
    """An ONNX Runtime session of ``convs`` x (Conv(3x3, pad 1) + Relu) with these weights, one thread; None without it."""
    try:
        import onnxruntime as ort
    except ImportError:
        return None
    import torch

    conv = torch.nn.Conv2d(w.shape[1], w.shape[0], 3, 1, 1)
    with torch.no_grad():
        conv.weight.copy_(torch.from_numpy(w))
        conv.bias.copy_(torch.from_numpy(b))
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(torch.nn.Sequential(*[conv, torch.nn.ReLU()] * convs), (torch.zeros(1, w.shape[1], side, side),), buf,
                          input_names=["x"], output_names=["y"], dynamic_axes={"x": {0: "n"}}, dynamo=False,
                          opset_version=17)
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = 1, 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(buf.getvalue(), so, providers=["CPUExecutionProvider"])


def _winograd(x_nhwc, w, b, convs: int):
    """Callables for the winograd loops on slices: the chain of convolutions, and its three parts."""
    from percopt_cli.perception.winograd import SLICE
    from percopt_cli.perception.winograd import kernels as K
    from percopt_cli.perception.winograd.net import kernel_transform

    n, side, _, c = x_nhwc.shape
    k = w.shape[0]
    U = kernel_transform(w)
    tiles = K.rows(SLICE * (side // 4) ** 2)
    src = np.zeros((n, side + 2, side + 2, c), np.float32)  # padded, as the network's maps are
    src[:, 1:-1, 1:-1] = x_nhwc
    out = np.zeros((n, side + 2, side + 2, k), np.float32)
    maps = np.zeros((2, SLICE, side + 2, side + 2, k), np.float32)  # a slice's maps between convolutions
    V, M = np.zeros((36, tiles, c), np.float32), np.zeros((36, tiles, k), np.float32)
    slices = [(s, min(SLICE, n - s)) for s in range(0, n, SLICE)]

    def conv():
        for s, m in slices:
            for i in range(convs):
                K._transform_in(src[s:s + m] if i == 0 else maps[(i - 1) % 2], V, m)
                K._gemm(V, U, M, K.rows(m * (side // 4) ** 2))
                dst = out[s:s + m] if i == convs - 1 else maps[i % 2]
                K._transform_out(M, b, dst, dst, m, False)
        return out[:, 1:-1, 1:-1]

    rows = K.rows(SLICE * (side // 4) ** 2)
    each = len(slices) * convs
    parts = {
        "  input transform": lambda: [K._transform_in(maps[0], V, SLICE) for _ in range(each)],
        "  products": lambda: [K._gemm(V, U, M, rows) for _ in range(each)],
        "  output transform": lambda: [K._transform_out(M, b, maps[1], maps[1], SLICE, False) for _ in range(each)],
    }
    return conv, parts


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--images", type=int, default=256)
    p.add_argument("--channels", type=int, default=32)
    p.add_argument("--side", type=int, default=16)
    p.add_argument("--convs", type=int, default=4)
    p.add_argument("--rounds", type=int, default=15)
    args = p.parse_args()
    import torch

    torch.set_num_threads(1)
    n, c, side, convs = args.images, args.channels, args.side, args.convs
    rng = np.random.default_rng(0)
    x = rng.normal(size=(n, c, side, side)).astype(np.float32)
    w = (rng.normal(size=(c, c, 3, 3)) / np.sqrt(9 * c)).astype(np.float32)
    b = rng.normal(size=c).astype(np.float32) * 0.1
    xt, wt, bt = torch.from_numpy(x), torch.from_numpy(w), torch.from_numpy(b)
    xcl, wcl = xt.contiguous(memory_format=torch.channels_last), wt.contiguous(memory_format=torch.channels_last)
    x_nhwc = np.ascontiguousarray(x.transpose(0, 2, 3, 1))
    ref = xt.double()
    for _ in range(convs):
        ref = torch.relu(torch.nn.functional.conv2d(ref, wt.double(), bt.double(), padding=1))
    ref = ref.numpy().transpose(0, 2, 3, 1)

    def chain(conv, x0):
        y = x0
        for _ in range(convs):
            y = torch.relu(conv(y))
        return y

    scale = float(np.abs(ref).max())
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; torch {torch.__version__} "
          f"({torch.backends.cpu.get_cpu_capability()}), 1 thread; {n} images, {c} -> {c} channels, "
          f"{side} x {side}, {convs} convolutions in a chain; {_load()}")

    conv, parts = _winograd(x_nhwc, w, b, convs)
    fns = {
        "torch direct, channels_last": lambda: chain(lambda y: torch.nn.functional.conv2d(y, wcl, bt, padding=1), xcl),
        "torch direct, NCHW": lambda: chain(lambda y: torch.nn.functional.conv2d(y, wt, bt, padding=1), xt),
    }
    outputs = {"torch direct, channels_last": lambda: fns["torch direct, channels_last"]().permute(0, 2, 3, 1)}
    if torch._nnpack_available():
        fns["NNPACK (torch)"] = lambda: chain(lambda y: torch._nnpack_spatial_convolution(y, wt, bt, [1, 1]), xt)
        outputs["NNPACK (torch)"] = lambda: fns["NNPACK (torch)"]().permute(0, 2, 3, 1)
    sess = _onnx_conv(w, b, side, convs)
    if sess is not None:
        fns["ONNX Runtime"] = lambda: sess.run(["y"], {"x": x})[0]
        outputs["ONNX Runtime"] = lambda: fns["ONNX Runtime"]().transpose(0, 2, 3, 1)
    fns["winograd (percopt)"] = conv
    outputs["winograd (percopt)"] = conv
    fns.update(parts)
    with torch.inference_mode():
        med = _rounds(fns, args.rounds)
        diff = {k: float(np.abs(np.asarray(f()) - ref).max()) / scale for k, f in outputs.items()}
    base = med["torch direct, channels_last"]
    print(f"\n[per convolution, {n} images, 1 thread] {_load()}")
    print(f"  {'':32s} {'ms':>8s} {'x torch CL':>10s} {'max rel diff':>13s}")
    for k, v in med.items():
        d = f"{diff[k]:13.1e}" if k in diff else ""
        ratio = "" if k.startswith(" ") else f"{base / v:10.2f}"  # the winograd parts: times only
        print(f"  {k:32s} {v / convs * 1e3:8.2f} {ratio:>10s} {d}")

    from percopt_cli.perception.winograd import kernels as K

    tiles = K.rows(16 * (side // 4) ** 2)
    V = rng.normal(size=(36, tiles, c)).astype(np.float32)
    U = rng.normal(size=(36, c, c)).astype(np.float32)
    M = np.empty((36, tiles, c), np.float32)
    Vt, Ut, Mt = torch.from_numpy(V), torch.from_numpy(U), torch.from_numpy(M)
    gemms = {"intrinsic 6 x 16 block": lambda: K._gemm(V, U, M, tiles),
             "torch.bmm (MKL)": lambda: torch.bmm(Vt, Ut, out=Mt), "numpy.matmul": lambda: np.matmul(V, U, out=M)}
    med = _rounds(gemms, args.rounds * 4)
    flop = 2.0 * 36 * tiles * c * c
    print(f"\n[the products of one slice: 36 x ({tiles} x {c}) @ ({c} x {c}), 1 thread] {_load()}")
    for k, v in med.items():
        print(f"  {k:32s} {flop / v / 1e9:8.1f} GFLOP/s")


if __name__ == "__main__":
    main()

"""Inference backends: ways to run a loaded network's forward pass, behind one interface.

A backend is a callable ``backend(images (N, H, W, 3) uint8 numpy) -> dict`` of torch
tensors with the keys the estimator and the confidence read (:func:`output_keys`:
``pixel``, and ``prob``, ``loc``, ``near`` where the head has them), the same as the
eager network's. Every backend is built here from our own module: nothing is ever read
from a file but the state dict (no ``torch.jit.load``, no user ``.onnx``).

``eager``
    The network as trained, fp32 (the reference; the estimator's outputs before backends).
``channels_last``
    The same modules with NHWC weights (the camera's NHWC images need no transpose).
``jit``
    ``torch.jit.trace`` + ``torch.jit.freeze`` of the channels_last network: batch norms
    folded into the convolutions, oneDNN-fused convolution + ReLU (+ add).
``onnx``
    ONNX Runtime (a dependency), exported in memory by
    ``torch.onnx.export``: fused NCHWc convolutions; the batch is split over the threads,
    and its outputs are bit-identical for any thread count and any batch split
    (tests/test_backends.py).
``int8``
    x86 post-training quantization (``torch.ao`` FX mode, ``x86`` engine) of the body,
    calibrated on fresh rendered images; the head stays fp32. Lossy.
``bf16``
    ``torch.autocast`` bfloat16 on the channels_last network; only on a CPU with bf16
    instructions (``avx512_bf16`` or ``amx_bf16``): without them it runs many times
    slower, so it is refused there. Lossy.

``perception.backend: auto`` is a fixed order (:data:`AUTO_ORDER`, :func:`auto_name`): on a
CPU the first of onnx, jit, eager that can run here; on another device eager. Nothing is
timed, so the backend, and with it the bytes, depend only on what is installed, never on
a measurement or a file (the figures behind the order: docs/performance-perception.md).
Lossy backends (int8, bf16) run only when named (docs/perception.md, "Inference
backends"). Every backend but eager folds the input normalization into a patch stem
(:func:`_fold_normalization`).
"""

from __future__ import annotations

import copy
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from percopt_cli.core.errors import ConfigError
from percopt_cli.core.machine import cpu_flags

__all__ = [
    "NAMES", "CHOICES", "LOSSLESS", "AUTO_ORDER", "Choice", "output_keys", "unavailable", "build", "auto_name",
    "cpu_flags",
]

NAMES = ("eager", "channels_last", "jit", "onnx", "int8", "bf16")
CHOICES = ("auto", *NAMES)
LOSSLESS = ("eager", "channels_last", "jit", "onnx")
"""fp32 backends: the same function up to rounding (summation order). auto chooses among these only."""

AUTO_ORDER = ("onnx", "jit", "eager")
"""``perception.backend: auto`` on a CPU: the first of these that can run here (:func:`auto_name`). ONNX
Runtime first: the fastest lossless library backend on the closed loop measured (docs/performance-perception.md)."""

BF16_FLAGS = ("avx512_bf16", "amx_bf16")

SPLIT_MIN, SPLIT_PARTS = 16, 4
"""onnx slices a batch (:class:`_Onnx`) into slices of at least ``SPLIT_MIN`` images, about ``SPLIT_PARTS`` per
thread, where that gives every thread two slices or more."""



def output_keys(arch) -> tuple[str, ...]:
    """The outputs inference keeps: the position and what the confidence reads (perception/confidence.py)."""
    if arch.head == "regress":
        return ("pixel",)
    if arch.head == "heatmap" and arch.window:
        return ("pixel", "prob", "loc", "near")
    return ("pixel", "prob", "loc")


def unavailable(name: str, device: str = "cpu", flags: frozenset[str] | None = None) -> str | None:
    """Why backend ``name`` cannot run here, or None when it can."""
    if name not in NAMES:
        return f"unknown backend {name!r}; expected one of {', '.join(CHOICES)}"
    if device != "cpu" and name != "eager":
        return f"{name} is a CPU backend; on {device} only eager runs"
    if name == "bf16":
        have = cpu_flags() if flags is None else flags
        if not any(f in have for f in BF16_FLAGS):
            return ("bf16 needs a CPU with bf16 instructions (avx512_bf16 or amx_bf16); this one has none, and "
                    "bf16 would run many times slower than eager here")
    if name == "onnx":
        import importlib.util

        missing = [m for m in ("onnxruntime", "onnx") if importlib.util.find_spec(m) is None]
        if missing:  # onnx: torch.onnx.export writes the graph with it
            return f"onnx needs {' and '.join(missing)} (percopt's dependencies): pip install onnxruntime onnx"
    if name == "int8" and "x86" not in torch.backends.quantized.supported_engines:
        return "int8 needs torch's x86 quantization engine, which this torch build lacks"
    return None


# --------------------------------------------------------------------------- the backends


def _float_nchw(images: np.ndarray) -> torch.Tensor:
    """uint8 NHWC -> float32 NCHW view with channels_last strides (numpy converts faster than torch)."""
    return torch.from_numpy(np.ascontiguousarray(images).astype(np.float32)).permute(0, 3, 1, 2)


def _fold_normalization(model) -> bool:
    """Fold ``(x - mean) / std`` into a patch stem's convolution, in place; False where it is not exact.

    A patch stem has no padding, so every output sees only image pixels:
    ``W * ((x - m) / s) = (W / s) * x - sum(W m / s)`` (a bias). A padded stem would see
    normalized zeros at the border, which raw zeros are not: it keeps the normalization.
    """
    conv = model.body.stem[0]
    if model.arch.stem != "patch" or conv.padding != (0, 0) or conv.bias is not None:
        return False
    with torch.no_grad():
        scale = (1.0 / model.std).view(1, 3, 1, 1)
        w = conv.weight * scale
        bias = -(w * model.mean.view(1, 3, 1, 1)).sum(dim=(1, 2, 3))
        folded = torch.nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, 0, bias=True)
        folded.weight.copy_(w)
        folded.bias.copy_(bias)
    model.body.stem[0] = folded.to(conv.weight.device)
    return True


class _Core(torch.nn.Module):
    """The network from float NCHW grey levels (or uint8 NHWC, ``from_uint8``) to a tuple of outputs.

    Works on its own copy of the model, with the input normalization folded into the
    stem where that is exact (:func:`_fold_normalization`).
    """

    def __init__(self, model, keys: tuple[str, ...], from_uint8: bool = False) -> None:
        super().__init__()
        self.model, self.keys, self.from_uint8 = copy.deepcopy(model).eval(), keys, from_uint8
        self.folded = _fold_normalization(self.model)

    def forward(self, x: torch.Tensor):
        if self.from_uint8:
            x = x.permute(0, 3, 1, 2).float()
        m = self.model
        if not self.folded:
            x = torch.addcmul(-m.mean / m.std, x, 1.0 / m.std)
        out = m.forward_float(x)
        return tuple(out[k] for k in self.keys)


class _Eager:
    name = "eager"

    def __init__(self, model, device: str = "cpu") -> None:
        self.model, self.device = model, device

    def __call__(self, images: np.ndarray) -> dict:
        return self.model(torch.from_numpy(np.ascontiguousarray(images)).to(self.device))


class _Torch:
    """channels_last, jit, int8 and bf16: a module on float NCHW input returning a tuple."""

    def __init__(self, name: str, module, keys: tuple[str, ...], autocast: bool = False) -> None:
        self.name, self.module, self.keys, self.autocast = name, module, keys, autocast

    def __call__(self, images: np.ndarray) -> dict:
        x = _float_nchw(images)
        if self.autocast:
            with torch.autocast("cpu", dtype=torch.bfloat16):
                out = self.module(x)
            out = tuple(o.float() if o.is_floating_point() else o for o in out)
        else:
            out = self.module(x)
        return dict(zip(self.keys, out, strict=True))


class _Onnx:
    """ONNX Runtime on an in-memory export; a large batch is cut into slices that the threads take in turn.

    A batch of at least :data:`SPLIT_MIN` images per slice and two slices per torch thread
    runs as slices of about a :data:`SPLIT_PARTS`-th of each thread's share, on one
    session with one intra-op thread, from a pool of as many threads as torch has (ONNX
    Runtime's ``run`` is thread-safe and releases the GIL). The images are independent, so
    the threads never meet inside an operator, and a thread slowed by a busy core takes
    fewer slices. Smaller batches run whole on a session with the torch thread count as its
    intra-op threads. Slicing is faster at batch 256 (docs/performance-perception.md), and
    the outputs are the same bits for any thread count and any split
    (tests/test_backends.py). Idle threads sleep (no spinning): the loop's other work, and
    a neighbour, keeps its cores.
    """

    name = "onnx"

    def __init__(self, blob: bytes, keys: tuple[str, ...]) -> None:
        self.blob, self.keys = blob, keys
        self._sessions: dict = {}
        self._pool: ThreadPoolExecutor | None = None
        self._pool_size = 0

    def _session(self, threads: int):
        import onnxruntime as ort

        if threads not in self._sessions:
            so = ort.SessionOptions()
            so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
            so.add_session_config_entry("session.intra_op.allow_spinning", "0")
            so.log_severity_level = 3
            self._sessions[threads] = ort.InferenceSession(self.blob, so, providers=["CPUExecutionProvider"])
        return self._sessions[threads]

    def _slice(self, images: np.ndarray) -> list[np.ndarray]:
        return self._session(1).run(list(self.keys), {"images": images})

    def __call__(self, images: np.ndarray) -> dict:
        images = np.ascontiguousarray(images)
        n = torch.get_num_threads()
        size = max(SPLIT_MIN, -(-len(images) // (SPLIT_PARTS * n)))
        if n <= 1 or len(images) < 2 * n * size:
            out = self._session(n).run(list(self.keys), {"images": images})
        else:
            if self._pool_size != n:
                if self._pool is not None:
                    self._pool.shutdown(wait=False)
                self._pool = ThreadPoolExecutor(n, thread_name_prefix="percopt-onnx")
                self._pool_size = n
            self._session(1)  # made here, not by two threads at once
            parts = list(self._pool.map(self._slice, [images[i:i + size] for i in range(0, len(images), size)]))
            out = [np.concatenate(pieces) for pieces in zip(*parts, strict=True)]
        return {k: torch.from_numpy(v) for k, v in zip(self.keys, out, strict=True)}


def _example(model, n: int = 2) -> np.ndarray:
    s = int(model.arch.image_size)
    return np.random.default_rng(0).integers(0, 256, (n, s, s, 3), dtype=np.uint8)


def _channels_last(model, keys):
    return _Core(model, keys).to(memory_format=torch.channels_last).eval()


def _jit(model, keys):
    core = _channels_last(model, keys)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(core, (_float_nchw(_example(model)),), check_trace=False)
        return torch.jit.freeze(traced)


def _onnx_blob(model, keys) -> bytes:
    import io

    buf = io.BytesIO()
    core = _Core(model, keys, from_uint8=True).eval()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(core, (torch.from_numpy(_example(model)),), buf, input_names=["images"],
                          output_names=list(keys), dynamic_axes={"images": {0: "n"}}, dynamo=False,
                          opset_version=17)
    return buf.getvalue()


def _int8(model, keys, calibration: np.ndarray):
    """The body quantized (x86 engine, per-channel weights, observers on ``calibration``), the rest fp32."""
    from torch.ao.quantization import get_default_qconfig_mapping
    from torch.ao.quantization.quantize_fx import convert_fx, prepare_fx

    core = _Core(model, keys).eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.backends.quantized.engine = "x86"
        body = prepare_fx(core.model.body, get_default_qconfig_mapping("x86"),
                          example_inputs=(_float_nchw(calibration[:2]),))
        m = core.model
        with torch.no_grad():
            for i in range(0, calibration.shape[0], 64):
                x = _float_nchw(calibration[i:i + 64])
                body(x if core.folded else torch.addcmul(-m.mean / m.std, x, 1.0 / m.std))
        core.model.body = convert_fx(body)
    return core


def build(name: str, model, device: str = "cpu", calibration: np.ndarray | None = None,
          flags: frozenset[str] | None = None):
    """Backend ``name`` for a loaded network (eval mode); ``calibration`` images for int8.

    Raises
    ------
    ConfigError
        The backend cannot run here (:func:`unavailable` says why), or int8 without calibration images.
    """
    why = unavailable(name, device, flags)
    if why is not None:
        raise ConfigError(f"perception.backend: {why}")
    keys = output_keys(model.arch)
    if name == "eager":
        return _Eager(model, device)
    if name == "channels_last":
        return _Torch(name, _channels_last(model, keys), keys)
    if name == "jit":
        return _Torch(name, _jit(model, keys), keys)
    if name == "onnx":
        return _Onnx(_onnx_blob(model, keys), keys)
    if name == "bf16":
        return _Torch(name, _channels_last(model, keys), keys, autocast=True)
    if calibration is None or len(calibration) == 0:
        raise ConfigError("perception.backend: int8 needs calibration images (a model with a data_config)")
    return _Torch(name, _int8(model, keys, calibration), keys)


# --------------------------------------------------------------------------- auto


def auto_name(device: str = "cpu", flags: frozenset[str] | None = None) -> str:
    """What ``perception.backend: auto`` runs: on a CPU the first of :data:`AUTO_ORDER` available here, else eager."""
    if device != "cpu":
        return "eager"
    return next(n for n in AUTO_ORDER if n == "eager" or unavailable(n, device, flags) is None)


@dataclass
class Choice:
    """What auto chose, and the line that says so."""

    name: str
    backend: object

    def line(self) -> str:
        return f"inference backend: {self.name} (auto: the first of {', '.join(AUTO_ORDER)} that runs here)"

"""How much memory the network needs per image, measured on the architecture itself.

:func:`train_footprint` (here), the evaluation's and the loop's footprints add up a job's
needs from these figures before the job starts (mini-batches, inference batches):

* *training*: the bytes autograd saves for the backward pass (every tensor the forward
  pass keeps, counted once per storage, the weights excluded), plus the activations'
  gradients of the same size;
* *inference*: the most bytes of module outputs alive at once in one forward pass under
  ``inference_mode`` (outputs are tracked until they are freed).

Both are the difference between a 2-image and a 1-image pass, so per-batch constants
(the weights, BatchNorm's statistics) do not count per image. A small network runs the
passes for real (tens of milliseconds); one whose passes would cost more than
:data:`CPU_FLOPS` runs them on torch's ``meta`` device, which propagates shapes without
computing (the same bytes, about a second of set-up: tests/test_resources.py).
"""

from __future__ import annotations

import functools
import math
import weakref
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from percopt_cli.core.resources import Footprint, Part
from percopt_cli.perception.model import Architecture, PerceptionNet, count_parameters


@dataclass(frozen=True)
class NetworkFootprint:
    """``train_per_image`` and ``infer_per_image`` working bytes, and the number of weights."""

    train_per_image: int
    infer_per_image: int
    params: int


CPU_FLOPS = 2e9
"""Passes cheaper than this (multiply-adds x 2, one image) run on the CPU; others on ``meta``."""


def _nbytes(t: torch.Tensor) -> int:
    return t.numel() * t.element_size() if t.device.type == "meta" else t.untyped_storage().nbytes()


def _key(t: torch.Tensor) -> int:
    """A tensor's storage (meta tensors have none: the tensor object itself)."""
    return id(t) if t.device.type == "meta" else t.untyped_storage().data_ptr()


def _device(model: nn.Module) -> torch.device:
    return next(model.parameters()).device


def _saved_bytes(model: PerceptionNet, n: int, size: int) -> int:
    weights = {_key(p) for p in model.parameters()}
    seen: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        if _key(t) not in weights:
            seen[_key(t)] = _nbytes(t)
        return t

    x = torch.zeros(n, 3, size, size, requires_grad=False, device=_device(model))
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        model.forward_float(x)
    return sum(seen.values())


def _live_peak(model: PerceptionNet, n: int, size: int) -> int:
    """The most bytes of module outputs alive at once in one inference pass (freed ones drop out)."""
    state = {"live": 0, "peak": 0}

    def freed(nbytes: int) -> None:
        state["live"] -= nbytes

    def hook(mod, inp, out):
        for t in out.values() if isinstance(out, dict) else (out if isinstance(out, tuple) else (out,)):
            if isinstance(t, torch.Tensor):
                nbytes = _nbytes(t)
                state["live"] += nbytes
                weakref.finalize(t, freed, nbytes)
        state["peak"] = max(state["peak"], state["live"])

    hooks = [m.register_forward_hook(hook) for m in model.modules() if not list(m.children())]
    try:
        with torch.inference_mode():
            model.forward_float(torch.zeros(n, 3, size, size, device=_device(model)))
    finally:
        for h in hooks:
            h.remove()
    return state["peak"]


def _flops(arch: Architecture) -> float:
    """About the multiply-adds x 2 of one image through the body (its 3x3 convolutions): only
    to choose where the passes run."""
    side = arch.image_size / arch.stem_stride
    total = 2.0 * 27 * arch.width * side * side  # the stem
    cin = arch.width
    for i, blocks in enumerate(arch.depth):
        c = arch.width * 2**i
        side = arch.image_size / (arch.stem_stride * 2**i)
        total += 2.0 * 9 * side * side * (cin * c + (2 * blocks - 1) * c * c)
        cin = c
    return total


@functools.lru_cache(maxsize=64)
def network_footprint(arch: Architecture) -> NetworkFootprint:
    """Measure ``arch``'s working bytes per image on a fresh model (batches of 1 and 2)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a few tiny passes: sharing them between threads only costs (seconds when busy)
    try:
        device = "cpu" if _flops(arch) <= CPU_FLOPS else "meta"
        with torch.device(device):
            model = PerceptionNet(arch)
        size = arch.image_size
        model.train()
        saved = _saved_bytes(model, 2, size) - _saved_bytes(model, 1, size)
        model.eval()
        outputs = _live_peak(model, 2, size) - _live_peak(model, 1, size)
    finally:
        torch.set_num_threads(threads)
    return NetworkFootprint(train_per_image=2 * max(saved, 0), infer_per_image=max(outputs, 0),
                            params=count_parameters(model))


def model_footprint(model: nn.Module) -> NetworkFootprint:
    """:func:`network_footprint` of a loaded model's architecture."""
    return network_footprint(model.arch)


def train_footprint(*, n_images: int, image_shape: tuple[int, int, int], batch: int, params: int,
                    train_per_image: int, infer_per_image: int, infer_batch: int = 1024,
                    out: Path | None = None) -> Footprint:
    """Memory and disk of ``percopt train``: a mini-batch through the network and back,
    the weights with their gradients and AdamW's two moments, the dataset's labels, and
    model.pt plus the checkpoint (weights and moments) on disk.

    ``train_per_image`` / ``infer_per_image``: the network's working bytes per image
    (activations kept for the backward pass, or one forward pass), from the perception
    package.
    """
    img = int(math.prod(image_shape))
    batch = max(1, min(batch, n_images))
    ib = max(1, min(infer_batch, n_images))
    job = f"{n_images:,} images, batches of {batch:,}"
    mem = (
        Part("mini-batch", batch * (img * 9 + train_per_image), "lower train.batch_size"),
        Part("inference batch", ib * (img * 5 + infer_per_image), ""),
        Part("weights, gradients, AdamW moments", 16 * params, "choose a smaller model (model.preset)"),
        Part("labels and split", n_images * 64, ""),
        Part("fixed", 256 << 20, ""),
    )
    disk = (
        Part("model.pt", 4 * params + (64 << 10), "choose a smaller model (model.preset)"),
        Part("checkpoint.pt", 12 * params + (64 << 10), "choose a smaller model (model.preset)"),
        Part("train.mcap and model.json", 1 << 20, ""),
    )
    return Footprint("train", job, mem, disk, out)

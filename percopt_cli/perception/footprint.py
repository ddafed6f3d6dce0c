"""How much memory the network needs per image, measured on the architecture itself.

:mod:`percopt_cli.core.resources` adds up a job's needs from these figures before the
job starts (``train``'s mini-batch, ``evaluate``'s and ``simulate``'s inference batches):

* *training*: the bytes autograd saves for the backward pass (every tensor the forward
  pass keeps, counted once per storage, the weights excluded), plus the activations'
  gradients of the same size;
* *inference*: the most bytes of module outputs alive at once in one forward pass under
  ``inference_mode`` (outputs are tracked until they are freed).

Both are the difference between a 2-image and a 1-image pass, so per-batch constants
(the weights, BatchNorm's statistics) do not count per image.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import torch
from torch import nn

from percopt_cli.perception.model import Architecture, PerceptionNet, count_parameters


@dataclass(frozen=True)
class NetworkFootprint:
    """``train_per_image`` and ``infer_per_image`` working bytes, and the number of weights."""

    train_per_image: int
    infer_per_image: int
    params: int


def _saved_bytes(model: PerceptionNet, n: int, size: int) -> int:
    weights = {p.untyped_storage().data_ptr() for p in model.parameters()}
    seen: dict[int, int] = {}

    def pack(t: torch.Tensor) -> torch.Tensor:
        st = t.untyped_storage()
        if st.data_ptr() not in weights:
            seen[st.data_ptr()] = st.nbytes()
        return t

    x = torch.zeros(n, 3, size, size, requires_grad=False)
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
                nbytes = t.untyped_storage().nbytes()
                state["live"] += nbytes
                weakref.finalize(t, freed, nbytes)
        state["peak"] = max(state["peak"], state["live"])

    hooks = [m.register_forward_hook(hook) for m in model.modules() if not list(m.children())]
    try:
        with torch.inference_mode():
            model.forward_float(torch.zeros(n, 3, size, size))
    finally:
        for h in hooks:
            h.remove()
    return state["peak"]


def network_footprint(arch: Architecture) -> NetworkFootprint:
    """Measure ``arch``'s working bytes per image on a fresh model (batches of 1 and 2; milliseconds)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a few tiny passes: sharing them between threads only costs (seconds when busy)
    try:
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

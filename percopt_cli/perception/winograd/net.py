"""The folded network: the stem and blocks with their batch norms folded in, run in slices on threads.

:class:`WinogradNet` takes a :class:`~percopt_cli.perception.model.PerceptionNet` whose
patch stem has the input normalization folded in (``backends._Core``), folds each batch
norm into the convolution before it (:func:`fold_bn`), transforms the 3x3 kernels once
(:func:`kernel_transform`) and runs :func:`.kernels.body` on slices of
:data:`~percopt_cli.perception.winograd.SLICE` images: as many threads as torch has take
the slices in turn, each with its own workspace (the kernels release the GIL). Each image's
features depend on that image only, so they are the same bits for any thread count and
any batch. The head runs in torch on the features, as eager's does (whose last bits may
depend on the batch size: a few 1e-6 px).
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from torch.nn.utils.fusion import fuse_conv_bn_weights

from percopt_cli.perception.winograd import SLICE, unsupported
from percopt_cli.perception.winograd.kernels import body, rows

__all__ = ["G", "fold_bn", "kernel_transform", "WinogradNet"]

G = np.array([[1 / 4, 0, 0], [-1 / 6, -1 / 6, -1 / 6], [-1 / 6, 1 / 6, -1 / 6],
              [1 / 24, 1 / 12, 1 / 6], [1 / 24, -1 / 12, 1 / 6], [0, 0, 1]])
"""The kernel transform ``G`` of F(4x4, 3x3) (the input and output transforms are in :mod:`.kernels`)."""


def kernel_transform(weight: np.ndarray) -> np.ndarray:
    """``U = G g G^T`` of 3x3 kernels ``(K, C, 3, 3)`` as ``(36, C, K)`` float32 (computed in float64)."""
    u = np.einsum("ar,kcrs,bs->abck", G, weight.astype(np.float64), G)
    return np.ascontiguousarray(u.reshape(36, weight.shape[1], weight.shape[0]), dtype=np.float32)


def fold_bn(weight: torch.Tensor, bias, bn) -> tuple[np.ndarray, np.ndarray]:
    """A convolution followed by an eval-mode batch norm as one convolution: (weight, bias) in float64.

    torch's own folding (``torch.nn.utils.fusion.fuse_conv_bn_weights``, as ``torch.ao``
    fuses), on float64 copies so the folded float32 weights are rounded once.
    """
    def d(t):
        return None if t is None else t.detach().double()

    with torch.no_grad():
        w, b = fuse_conv_bn_weights(d(weight), d(bias), d(bn.running_mean), d(bn.running_var), bn.eps,
                                    d(bn.weight), d(bn.bias))
    return w.detach().numpy(), b.detach().numpy()


class _Workspace:
    """One thread's buffers for a slice of ``size`` images; the maps' borders stay zero."""

    def __init__(self, size: int, side: int, width: int, patch: int) -> None:
        tiles, pixels = rows(size * (side // 4) ** 2), rows(size * side * side)
        self.P = np.zeros((1, pixels, patch), np.float32)
        self.Q = np.zeros((1, pixels, width), np.float32)
        self.maps = np.zeros((2, size, side + 2, side + 2, width), np.float32)
        self.V = np.zeros((36, tiles, width), np.float32)
        self.M = np.zeros((36, tiles, width), np.float32)


class WinogradNet:
    """The folded network: ``WinogradNet(model)(images uint8 (N, H, W, 3)) -> the head's outputs``.

    ``model`` is a :class:`~percopt_cli.perception.model.PerceptionNet` whose patch stem has
    the input normalization folded in (``perception/backends.py``'s ``_fold_normalization``).
    """

    def __init__(self, model) -> None:
        arch = model.arch
        why = unsupported(arch)
        if why is not None:
            raise ValueError(why)
        stem_conv, stem_bn = model.body.stem[0], model.body.stem[1]
        w, b = fold_bn(stem_conv.weight, stem_conv.bias, stem_bn)
        self.stride, self.width = arch.stem_stride, arch.width
        self.side = arch.image_size // arch.stem_stride
        # patch element (dy, dx, channel) of the NHWC image, as _stem gathers it
        self.stem_w = np.ascontiguousarray(w.transpose(2, 3, 1, 0).reshape(1, -1, w.shape[0]), dtype=np.float32)
        self.stem_b = b.astype(np.float32)
        us, bs = [], []
        for block in model.body.stages[0]:
            for conv, bn in ((block.conv1, block.bn1), (block.conv2, block.bn2)):
                w, b = fold_bn(conv.weight, None, bn)
                us.append(kernel_transform(w))
                bs.append(b.astype(np.float32))
        self.U, self.B = np.stack(us), np.stack(bs)
        self.head = model.head
        self._local = threading.local()
        self._pool: ThreadPoolExecutor | None = None
        self._pool_size = 0

    def _workspace(self) -> _Workspace:
        ws = getattr(self._local, "ws", None)
        if ws is None:
            ws = self._local.ws = _Workspace(SLICE, self.side, self.width, self.stride * self.stride * 3)
        return ws

    def _run(self, images: np.ndarray, feats: np.ndarray, start: int) -> None:
        ws = self._workspace()
        n = min(SLICE, images.shape[0] - start)
        body(images[start:start + n], self.stride, self.stem_w, self.stem_b, self.U, self.B,
              feats[start:start + n], ws.P, ws.Q, ws.maps, ws.V, ws.M, n)

    def features(self, images: np.ndarray, threads: int) -> np.ndarray:
        """The body's output ``(N, h, w, K)`` float32 of uint8 images ``(N, H, W, 3)``.

        Raises ValueError for any other shape or type: the compiled loops read by address.
        """
        size = self.side * self.stride
        if images.ndim != 4 or images.shape[1:] != (size, size, 3) or images.dtype != np.uint8:
            raise ValueError(f"expected uint8 images of shape (N, {size}, {size}, 3), got "
                             f"{images.dtype} {list(images.shape)}")
        n = images.shape[0]
        flat = np.ascontiguousarray(images).reshape(n, size, size * 3)
        feats = np.empty((n, self.side, self.side, self.width), np.float32)
        starts = range(0, n, SLICE)
        if threads <= 1 or len(starts) < 2:
            for s in starts:
                self._run(flat, feats, s)
            return feats
        if self._pool_size != threads:
            if self._pool is not None:
                self._pool.shutdown(wait=False)
            self._pool, self._pool_size = ThreadPoolExecutor(threads, thread_name_prefix="percopt-winograd"), threads
        for _ in self._pool.map(lambda s: self._run(flat, feats, s), starts):
            pass
        return feats

    def __call__(self, images: np.ndarray) -> dict:
        """The head's outputs (torch tensors) for uint8 images ``(N, H, W, 3)``."""
        threads = torch.get_num_threads()
        f = torch.from_numpy(self.features(images, threads)).permute(0, 3, 1, 2)
        # The head's few small operators on one thread: with two, torch's OpenMP workers spin
        # after them and hold a core that the next batch's slices need (8 ms of 24 here).
        torch.set_num_threads(1)
        try:
            return self.head(f)
        finally:
            torch.set_num_threads(threads)

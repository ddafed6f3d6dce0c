"""What one training step feeds the network: the learning-rate schedule, the normalized and
augmented batch, and the pool of hard examples mixed into it.

Schedule (one-cycle cosine, :func:`lr_at`): the learning rate rises linearly from
``lr / 10`` to ``lr`` over the first 5 % of the steps, then follows
``lr (1 + cos(pi s)) / 2`` down to ``lr / 1000``, ``s`` the fraction of the remaining steps
done. Progress is counted in optimizer steps only, so the schedule never depends on the
clock.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from percopt_cli.perception.sources import Batch

__all__ = ["AUGMENT", "POOL_BATCHES", "lr_at", "noise_bank", "prepare_batch", "normalization", "HardPool"]

AUGMENT = {"brightness": 0.05, "contrast": 0.05, "noise": 2.0}  # fraction, fraction, grey levels
POOL_BATCHES = 8  # hard-example mining keeps the hardest of about this many batches


def lr_at(frac: float, peak: float) -> float:
    """One-cycle cosine learning rate at training fraction ``frac`` in [0, 1] (module docstring)."""
    warm = 0.05
    frac = min(max(frac, 0.0), 1.0)
    if frac < warm:
        return peak * (0.1 + 0.9 * frac / warm)
    s = (frac - warm) / (1 - warm)
    return peak * (1e-3 + (1 - 1e-3) * 0.5 * (1 + math.cos(math.pi * s)))


def noise_bank(seed: int, size: int = 1 << 22) -> torch.Tensor:
    """Standard normal samples that :func:`prepare_batch` slices its sensor noise from.

    Drawing fresh normals for every pixel of every batch costs as much as the network's
    forward pass; a window at a random offset of a fixed bank is as good for a light
    augmentation and costs one read.
    """
    return torch.randn(size, generator=torch.Generator().manual_seed(seed))


def _to_float(images: np.ndarray, device: str) -> torch.Tensor:
    """uint8 ``(N, H, W, 3)`` -> float ``(N, 3, H, W)`` (a channels-last view) on ``device``."""
    if device == "cpu":
        # numpy's uint8 -> float32 conversion is several times faster than torch's on a CPU
        return torch.from_numpy(np.asarray(images, dtype=np.float32)).permute(0, 3, 1, 2)
    raw = torch.from_numpy(np.ascontiguousarray(images)).pin_memory().to(device, non_blocking=True)
    return raw.permute(0, 3, 1, 2).float()  # a quarter of the bytes over the bus, converted there


def prepare_batch(images: np.ndarray, mean: torch.Tensor, std: torch.Tensor, g: torch.Generator | None,
                  bank: torch.Tensor | None, device: str = "cpu") -> torch.Tensor:
    """uint8 ``(N, H, W, 3)`` -> normalized float ``(N, 3, H, W)`` on ``device``, optionally augmented.

    The light photometric augmentation (``g`` given) is, per image, a brightness offset
    ``o ~ U(-b, b) * 255``, a contrast gain ``k ~ 1 + U(-c, c)`` about the image mean
    ``m`` and Gaussian sensor noise ``s n`` (``AUGMENT``; ``n`` a window of ``bank`` at a
    random offset): ``x' = k (x - m) + m + o + s n``. It is fused with the normalization
    ``(x' - mu) / sigma`` into one multiply-add per pixel (memory traffic, not
    arithmetic, bounds this step on a CPU). No geometric change, so the position labels
    stay exact; no clipping to [0, 255] (the shifts are a few grey levels). ``mean``,
    ``std`` and ``bank`` live on ``device``; the random draws come from ``g`` on the CPU.
    """
    x = _to_float(images, device)
    n = x.shape[0]
    if g is None:
        return torch.addcmul(-mean / std, x, 1.0 / std)
    b, c, s = AUGMENT["brightness"], AUGMENT["contrast"], AUGMENT["noise"]
    off = ((torch.rand(n, 1, 1, 1, generator=g) * 2 - 1) * (b * 255)).to(x.device)
    gain = (1 + (torch.rand(n, 1, 1, 1, generator=g) * 2 - 1) * c).to(x.device)
    m = x[:, :, ::4, ::4].mean(dim=(1, 2, 3), keepdim=True)  # a 1/16 subsample is enough for the mean
    scale = gain / std  # (N, 3, 1, 1)
    shift = (m * (1 - gain) + off - mean) / std
    out = torch.addcmul(shift, x, scale)
    k = out.numel()
    if bank is not None and k <= bank.numel():
        start = int(torch.randint(0, bank.numel() - k + 1, (1,), generator=g))
        out.addcmul_(bank[start:start + k].view(out.shape), s / std)
    else:
        out.addcmul_(torch.randn(out.shape, generator=g).to(x.device), s / std)
    return out


def normalization(images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and std (grey levels) of a sample of training images."""
    x = images.reshape(-1, 3).astype(np.float64)
    return x.mean(axis=0), np.maximum(x.std(axis=0), 1.0)


class HardPool:
    """The highest-loss training images seen so far (hard-example mining, ``train.fresh.mine_share``).

    After every step the batch's images join the pool with their loss and only the
    ``capacity`` highest stay (ties: the earlier first); before a step the last ``k``
    images of the batch are replaced by the ``k`` hardest of the pool, which leave it and
    come back with their new loss. Deterministic, and saved in the checkpoint.
    """

    def __init__(self, k: int, capacity: int) -> None:
        self.k, self.capacity = int(k), int(capacity)
        self.images = self.states = self.labels = self.loss = None

    def __len__(self) -> int:
        return 0 if self.loss is None else int(self.loss.size)

    def mix(self, batch: Batch) -> Batch:
        if self.k == 0 or len(self) < self.k:
            return batch
        take = np.argsort(-self.loss, kind="stable")[:self.k]
        keep = np.setdiff1d(np.arange(len(self)), take)
        images = np.concatenate([batch.images[:-self.k], self.images[take]])
        states = np.concatenate([batch.states[:-self.k], self.states[take]])
        labels = np.concatenate([batch.labels[:-self.k], self.labels[take]])
        self.images, self.states, self.labels, self.loss = (a[keep] for a in (self.images, self.states,
                                                                              self.labels, self.loss))
        return Batch(images, states, labels)

    def add(self, batch: Batch, loss: np.ndarray) -> None:
        if self.k == 0:
            return
        parts = [(batch.images, batch.states, batch.labels, np.asarray(loss, dtype=np.float64))]
        if len(self):
            parts.insert(0, (self.images, self.states, self.labels, self.loss))
        images, states, labels, lv = (np.concatenate(a) for a in zip(*parts, strict=True))
        best = np.sort(np.argsort(-lv, kind="stable")[:self.capacity])
        self.images, self.states, self.labels, self.loss = images[best], states[best], labels[best], lv[best]

    def state_dict(self) -> dict:
        if not len(self):
            return {}
        return {"images": torch.from_numpy(self.images.copy()), "states": torch.from_numpy(self.states.copy()),
                "labels": torch.from_numpy(self.labels.copy()), "loss": torch.from_numpy(self.loss.copy())}

    def load_state_dict(self, d: dict) -> None:
        if d:
            self.images, self.states, self.labels, self.loss = (d[k].numpy() for k in ("images", "states", "labels",
                                                                                         "loss"))

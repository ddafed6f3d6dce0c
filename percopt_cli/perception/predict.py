"""The network's pixel estimates over a stream of batches or over dataset images (eager, no grad)."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator

import numpy as np
import torch

from percopt_cli.perception.model import PerceptionNet
from percopt_cli.perception.sources import Batch

__all__ = ["predict", "predict_pixels"]


def predict(model: PerceptionNet, batches: Iterable[Batch], device: str = "cpu",
            progress: Callable[[int], None] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel estimates ``(k, 2)``, true states ``(k, 3)`` and the images' ``(k,)`` indices in ``batches``' order.

    (The third array is ``arange(k)``; it keeps the signature open for callers that keep
    the images of the worst errors: :func:`percopt_cli.perception.evaluate.evaluate`.)
    """
    model.eval()
    preds, states = [], []
    with torch.inference_mode():
        for b in batches:
            x = torch.from_numpy(np.ascontiguousarray(b.images)).to(device)
            preds.append(model(x)["pixel"].double().cpu().numpy())
            states.append(np.asarray(b.states, dtype=np.float64))
            if progress is not None:
                progress(len(b.images))
    if not preds:
        return np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, np.int64)
    pred = np.concatenate(preds)
    return pred, np.concatenate(states), np.arange(pred.shape[0])


def predict_pixels(model: PerceptionNet, dataset, indices: np.ndarray, batch_size: int = 1024,
                   device: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Predicted pixel coordinates ``(k, 2)`` and true states ``(k, 3)`` of dataset images."""
    def chunks() -> Iterator[Batch]:
        for i in range(0, len(indices), batch_size):
            images, st, lab = dataset.read(indices[i:i + batch_size])
            yield Batch(images, np.asarray(st, dtype=np.float64), np.asarray(lab))

    pred, st, _ = predict(model, chunks(), device)
    return pred, st

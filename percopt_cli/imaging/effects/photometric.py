"""The per-pixel photometric stages (shadows, white balance, noise, sensor noise) in one compiled pass."""

from __future__ import annotations

from typing import Any

import numpy as np

from percopt_cli.imaging.effects._common import _c_flat, _kernels

PHOTO_SLOTS: dict[str, tuple[str, ...]] = {
    "shadows": ("masks", "sh_k", "sh_identity", "sh_lo"),
    "white_balance": ("gains", "wb_lo", "wb_hi"),
    "noise": ("noise_bank", "noise_off"),
    "sensor_noise": ("z8", "sn_off", "sn_a2", "sn_b", "sn_lut", "sn_table"),
}
_I64 = np.zeros(1, np.int64)
_PHOTO_ABSENT: dict[str, Any] = {
    "masks": None, "sh_k": _I64, "sh_identity": -1, "sh_lo": np.float32(0),
    "gains": None, "wb_lo": np.float32(0), "wb_hi": np.float32(255),
    "noise_bank": None, "noise_off": _I64,
    "z8": None, "sn_off": _I64, "sn_a2": np.float32(0), "sn_b": np.float32(0),
    "sn_lut": np.zeros(256, np.float32), "sn_table": False,
}


def photometric(images: np.ndarray, given: dict[str, dict[str, Any]]) -> None:
    """Apply the photometric stages ``given`` (slot -> the kernel's arguments) to a block in one pass.

    ``images (n, H, W, 3)`` uint8, C-contiguous, in place. The slots are those of
    :data:`PHOTO_SLOTS`, in that order; each image is read and written once
    (:func:`percopt_cli.imaging.fx_kernels.photometric`), with the same bytes as applying the
    stages one after the other.

    With sensor noise the images are visited in the order of their noise windows
    (``sn_off``): consecutive windows of the 2 MB bank then overlap (682 windows of 12 kB
    per block), so the bank is read from the cache, not from memory. Every image is
    independent: the order changes no byte.
    """
    order = list(PHOTO_SLOTS)
    if [order.index(k) for k in given] != sorted(order.index(k) for k in given):  # pragma: no cover
        raise AssertionError(f"photometric effects out of order: {list(given)}")
    if images.shape[0] == 0:
        return
    args: list[Any] = []
    for slot, names in PHOTO_SLOTS.items():
        prep = given.get(slot)
        args.extend(prep[k] if prep is not None else _PHOTO_ABSENT[k] for k in names)
    sn = given.get("sensor_noise")
    order = np.argsort(sn["sn_off"]) if sn is not None else np.arange(images.shape[0])
    _kernels().photometric(_c_flat(images), order.astype(np.int64, copy=False), *args)


def photo_slot(eff: Any) -> str | None:
    """The photometric slot of an effect (None: it is not a per-pixel photometric stage)."""
    return getattr(eff, "photo_slot", None)


def draw_photometric(frame, run: list) -> None:
    """Draw consecutive photometric effects (each with a :func:`photo_slot`) on a frame in one pass.

    Each effect's ``prepare(frame)`` gives its per-image parameters (numpy on ``(n,)``
    arrays, no pixel touched); :func:`photometric` then applies them image by image.
    """
    photometric(frame.images, {eff.photo_slot: eff.prepare(frame) for eff in run})

"""The top-down orthographic camera: world metres <-> continuous pixel coordinates."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from percopt_cli.core.config import CameraConfig

__all__ = ["Camera"]


@dataclass(frozen=True)
class Camera:
    """Top-down orthographic camera.

    Pixel convention (OpenCV's): continuous pixel coordinates ``(u, v)`` where integer
    values are pixel centres; column ``u`` grows with ``a`` (east), row ``v`` grows
    downwards (south), so row 0 is the top of the image (largest ``b``). Pixel ``(u, v)``
    covers ``[u - 0.5, u + 0.5) x [v - 0.5, v + 0.5)``.
    """

    size: int
    center: tuple[float, float]
    extent: float

    @classmethod
    def from_config(cls, cfg: CameraConfig) -> "Camera":
        return cls(size=cfg.size, center=tuple(cfg.center), extent=cfg.extent)

    @property
    def metres_per_pixel(self) -> float:
        return self.extent / self.size

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(a_min, a_max, b_min, b_max) of the area seen."""
        h = self.extent / 2
        return (self.center[0] - h, self.center[0] + h, self.center[1] - h, self.center[1] + h)

    def world_to_pixel(self, points: np.ndarray) -> np.ndarray:
        """World ``(N, 2)`` metres -> continuous pixel ``(N, 2)`` as (u, v)."""
        p = np.asarray(points, dtype=np.float64)
        s = self.metres_per_pixel
        a_min, _, _, b_max = self.bounds
        u = (p[..., 0] - a_min) / s - 0.5
        v = (b_max - p[..., 1]) / s - 0.5
        return np.stack([u, v], axis=-1)

    def pixel_to_world(self, pixels: np.ndarray) -> np.ndarray:
        """Continuous pixel ``(N, 2)`` as (u, v) -> world ``(N, 2)`` metres."""
        q = np.asarray(pixels, dtype=np.float64)
        s = self.metres_per_pixel
        a_min, _, _, b_max = self.bounds
        a = a_min + (q[..., 0] + 0.5) * s
        b = b_max - (q[..., 1] + 0.5) * s
        return np.stack([a, b], axis=-1)

    def pixel_centres(self) -> np.ndarray:
        """World coordinates of every pixel centre, ``(H, W, 2)``."""
        idx = np.arange(self.size, dtype=np.float64)
        uu, vv = np.meshgrid(idx, idx)
        return self.pixel_to_world(np.stack([uu, vv], axis=-1))

    def to_dict(self) -> dict:
        return {"size": self.size, "center": list(self.center), "extent": self.extent}

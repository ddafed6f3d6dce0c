"""The paper's road-pixel classes (Sec. 5): grid cells of the camera view that lie on the road."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from percopt_cli.core.config import CellsConfig
from percopt_cli.world.camera import Camera
from percopt_cli.world.scene import Scene

__all__ = ["CellTable", "road_cells"]


@dataclass(frozen=True)
class CellTable:
    """The paper's road-pixel classes: grid cells of the camera view that lie on the road.

    ``index (C, 2)`` (column ix, row iy of the grid; row 0 at the top), ``centres (C, 2)``
    in metres, ``cell_size (2,)`` metres.
    """

    nx: int
    ny: int
    origin: tuple[float, float]  # (a_min, b_max) of the grid
    cell_size: tuple[float, float]
    index: np.ndarray
    centres: np.ndarray

    @property
    def n_classes(self) -> int:
        return int(self.index.shape[0])

    def label(self, points: np.ndarray) -> np.ndarray:
        """Class ``(N,)`` int32 of each position: the road cell whose centre is nearest.

        A point strictly inside a class cell is nearest to that cell's own centre (the
        centres form a regular grid), so it is labelled by a table look-up; every other
        point (off the classes, outside the grid, or within 1e-9 of a cell edge, where a
        tie is possible) is labelled by a brute-force nearest search, whose ties resolve to
        the lowest class index. Both give the brute-force answer.
        """
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        out = np.empty(p.shape[0], np.int32)
        table = np.full((self.ny, self.nx), -1, np.int32)
        table[self.index[:, 1], self.index[:, 0]] = np.arange(self.n_classes, dtype=np.int32)
        gx = (p[:, 0] - self.origin[0]) / self.cell_size[0]
        gy = (self.origin[1] - p[:, 1]) / self.cell_size[1]
        ix, iy = np.floor(gx), np.floor(gy)
        eps = 1e-9
        inner = ((gx - ix > eps) & (gx - ix < 1 - eps) & (gy - iy > eps) & (gy - iy < 1 - eps)
                 & (ix >= 0) & (ix < self.nx) & (iy >= 0) & (iy < self.ny))
        cls = np.full(p.shape[0], -1, np.int32)
        cls[inner] = table[iy[inner].astype(np.intp), ix[inner].astype(np.intp)]
        fast = cls >= 0
        out[fast] = cls[fast]
        rest = np.flatnonzero(~fast)
        # Squared distances in blocks (no square root, bounded temporaries).
        step = max(1, (1 << 21) // max(1, self.centres.shape[0]))
        for s in range(0, rest.size, step):
            q = p[rest[s:s + step]]
            diff = q[:, None, :] - self.centres[None]
            d2 = diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1]
            out[rest[s:s + step]] = np.argmin(d2, axis=1)
        return out

    def to_dict(self) -> dict:
        return {
            "nx": self.nx,
            "ny": self.ny,
            "origin": list(self.origin),
            "cell_size": list(self.cell_size),
            "index": self.index.tolist(),
            "centres": self.centres.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "CellTable":
        return cls(
            nx=int(d["nx"]),
            ny=int(d["ny"]),
            origin=tuple(d["origin"]),
            cell_size=tuple(d["cell_size"]),
            index=np.asarray(d["index"], dtype=np.int64).reshape(-1, 2),
            centres=np.asarray(d["centres"], dtype=np.float64).reshape(-1, 2),
        )


def road_cells(scene: Scene, camera: Camera, cfg: CellsConfig, supersample: int = 8) -> CellTable:
    """Build the cell table: a ``nx x ny`` grid over the camera view; road cells are classes."""
    a_min, a_max, b_min, b_max = camera.bounds
    ca = (a_max - a_min) / cfg.nx
    cb = (b_max - b_min) / cfg.ny
    offs = (np.arange(supersample) + 0.5) / supersample
    ix, iy = np.meshgrid(np.arange(cfg.nx), np.arange(cfg.ny))
    ix, iy = ix.ravel(), iy.ravel()
    sa = a_min + (ix[:, None, None] + offs[None, :, None]) * ca
    sb = b_max - (iy[:, None, None] + offs[None, None, :]) * cb
    pts = np.stack(np.broadcast_arrays(sa, sb), axis=-1).reshape(-1, 2)
    frac = scene.drivable(pts).reshape(ix.size, -1).mean(axis=1)
    keep = frac >= cfg.min_road_fraction
    index = np.stack([ix[keep], iy[keep]], axis=-1)
    centres = np.stack([a_min + (index[:, 0] + 0.5) * ca, b_max - (index[:, 1] + 0.5) * cb], axis=-1)
    return CellTable(nx=cfg.nx, ny=cfg.ny, origin=(a_min, b_max), cell_size=(ca, cb), index=index, centres=centres)

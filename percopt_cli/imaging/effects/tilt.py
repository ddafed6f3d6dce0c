"""``tilt``: a slightly tilted camera (a fixed perspective warp)."""

from __future__ import annotations

import math

import numpy as np

from percopt_cli.imaging.effects._common import _Fx


def perspective_map(size: int, degrees: float, azimuth_degrees: float) -> tuple[np.ndarray, np.ndarray]:
    """Source coordinates ``(map_u, map_v)`` ``(size, size)`` float32 of a camera tilted by ``degrees``.

    A pinhole camera at height ``f`` (one focal length, the image half-width over
    ``tan(fov/2)`` with a 60 degree field of view) above the image centre, rotated by
    ``degrees`` about the horizontal axis perpendicular to the azimuth, sees the ground
    through the homography ``H = K R K^-1``; the map gives, for each output pixel, the
    pixel of the vertical view it shows; a translation keeps the image centre fixed (the
    camera is re-aimed at the same ground point), so the warp is a pure keystone.
    """
    c = (size - 1) / 2.0
    f = (size / 2.0) / math.tan(math.radians(30.0))
    kmat = np.array([[f, 0, c], [0, f, c], [0, 0, 1.0]])
    az = math.radians(azimuth_degrees)
    axis = np.array([-math.sin(az), -math.cos(az), 0.0])  # image axes: u east, v south
    t = math.radians(degrees)
    kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + math.sin(t) * kx + (1 - math.cos(t)) * kx @ kx
    hmat = kmat @ rot @ np.linalg.inv(kmat)
    # re-aim at the same ground point: the image centre stays put, the rest is keystoned
    cc = hmat @ np.array([c, c, 1.0])
    shift = np.array([[1.0, 0, c - cc[0] / cc[2]], [0, 1.0, c - cc[1] / cc[2]], [0, 0, 1.0]])
    hmat = shift @ hmat
    vv, uu = np.mgrid[0:size, 0:size].astype(np.float64)
    pts = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)])
    src = hmat @ pts
    mu = (src[0] / src[2]).reshape(size, size).astype(np.float32)
    mv = (src[1] / src[2]).reshape(size, size).astype(np.float32)
    return mu, mv


def warp(images: np.ndarray, map_u: np.ndarray, map_v: np.ndarray) -> None:
    """Resample every image through the same map (bilinear, edge replicated), in place.

    One fixed-point map (``cv2.convertMaps``) serves every image, so each image gets
    exactly the same arithmetic whatever the batch; one OpenCV call per image.
    """
    import cv2

    m1, m2 = cv2.convertMaps(np.ascontiguousarray(map_u, np.float32), np.ascontiguousarray(map_v, np.float32),
                             cv2.CV_16SC2)
    for i in range(images.shape[0]):
        images[i] = cv2.remap(images[i], m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


class Tilt(_Fx):
    """A camera tilted by ``degrees`` towards ``azimuth_degrees``: one fixed perspective warp of every image.

    Applied to clean images as well (it is the camera, not a nuisance). The label stays
    the world state: the vehicle appears where the tilted camera sees it.
    """

    name = "tilt"
    randomizes = False

    def __init__(self, r, cfg) -> None:
        super().__init__(r, cfg)
        self.map_u, self.map_v = perspective_map(r.camera.size, float(self.p["degrees"]),
                                                 float(self.p["azimuth_degrees"]))

    def apply(self, frame) -> None:
        warp(frame.images, self.map_u, self.map_v)

"""``marking`` and ``motion_blur``: the vehicle with a white roof square, smeared along its heading."""

from __future__ import annotations

import math

import numpy as np

from percopt_cli.imaging.effects._common import _Fx, _jitter, _kernels
from percopt_cli.imaging.effects.coverage import SquareCoverage

WHITE = np.array([244.0, 244.0, 240.0])


class MarkedVehicle(_Fx):
    """The vehicle with a white roof square (``marking``) and smeared along its heading (``motion_blur``).

    The red body and the white square are both tent-filtered squares (exact area and
    centroid, see :class:`SquareCoverage`); the blend is linear,
    ``x <- x + A_body (red - x) + A_mark (white - red)``. Motion blur averages the
    coverage over five positions along the heading spread over a length drawn uniformly
    in ``[0, max_px]`` (a static camera sees only the moving vehicle smeared); clean
    images are drawn without blur. The label stays the centre of the smear.
    """

    name = "marked_vehicle"
    randomizes = False

    def __init__(self, r, cfg) -> None:
        super().__init__(r, cfg)
        mk, mb = self.p.get("marking"), self.p.get("motion_blur")
        self.body = SquareCoverage(r.side_px)
        self.mark = SquareCoverage(r.side_px * float(mk["size"])) if mk else None
        self.max_px = float(mb["max_px"]) if mb else 0.0
        self.draws = 1 if mb else 0
        self.pad = int(math.ceil(self.max_px / 2)) + 1
        self.colour = np.asarray(r.config.vehicle_color, dtype=np.float64)
        if self.mark is not None and (self.mark.q, self.mark.a) != (self.body.q, self.body.a):
            raise AssertionError("marked vehicle: the mark and body tables must share their bins")  # pragma: no cover
        # smeared_coverage's tap offsets along the heading and the weight of each tap
        self._taps = np.linspace(-0.5, 0.5, 5) if self.max_px > 0 else np.array([0.0])
        self._tap_weight = np.float32(1.0 / len(self._taps))
        self._k = _kernels()

    def apply(self, frame) -> None:
        """One kernel call: per image the smeared body and mark coverage (:func:`smeared_coverage`'s
        sums, in float32 in the same order) and the stamp, with no block-sized temporary."""
        n = frame.n
        if n == 0:
            return
        lo, hi = self._lohi()
        if frame.clean or not self.draws:
            length = np.zeros(n)
        else:
            length = frame.draws[self.name][:, 0] * self.max_px
        ts = self._taps
        theta = frame.theta
        d = np.stack([np.cos(theta), -np.sin(theta)], axis=-1)
        ai = self.body.heading_bin(theta)
        red = np.clip(_jitter(self.colour[None], frame.gain[:, None], frame.offset[:, None]), lo, hi)
        body, mark = self.body, self.mark if self.mark is not None else self.body
        if self.mark is not None:
            white = np.clip(_jitter(WHITE[None], frame.gain[:, None], frame.offset[:, None]), lo, hi)
            diff = white - red
            mpad = self.pad + (body.patch - mark.patch) // 2
        else:
            diff, mpad = np.zeros_like(red), self.pad
        # the mark's patch origin relative to the body's (the same for every image)
        mdr = (mark.k_min - mpad) - (body.k_min - self.pad)
        self._k.marked_vehicle(frame.images, np.ascontiguousarray(frame.pixels, dtype=np.float64), d,
                               np.ascontiguousarray(length, dtype=np.float64), ai, ts, self._tap_weight,
                               body.table, body.q, body.a, body.k_min, self.pad, mark.table, mark.k_min, mpad,
                               self.mark is not None, mdr, mdr, red.astype(np.float32), diff, np.float32(lo),
                               np.float32(hi))

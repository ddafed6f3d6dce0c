"""``red_objects``: parked red cars, red roofs, dark cars with lit brake lights."""

from __future__ import annotations

import math

import numpy as np

from percopt_cli.imaging.effects._common import _box, _disc, _Fx, _jitter, _kernels

RED_CAR = np.array([[205, 28, 32], [225, 40, 36], [185, 22, 30]], np.float64)
ROOF = np.array([[190, 62, 46], [205, 40, 36], [165, 48, 40]], np.float64)
DARK_CAR = np.array([42.0, 44.0, 50.0])
BRAKE = np.array([250.0, 24.0, 20.0])


class RedObjects(_Fx):
    """Parked red cars, red roofs and dark cars with lit brake lights: red that is not the vehicle.

    Shapes come from banks drawn once (16 headings, supersampled coverage); each image
    draws a count per kind and, per object, a place, a heading and a colour. With
    probability ``near`` the first red car is parked right beside the vehicle (its edge
    one to three pixels from the vehicle's), which pulls a colour centroid by about a
    pixel and more; no object overlaps the vehicle itself.
    """

    name = "red_objects"
    ANGLES = 16

    def __init__(self, r, cfg) -> None:
        super().__init__(r, cfg)
        self.k = (int(self.p["cars"]), int(self.p["roofs"]), int(self.p["brake_lights"]))
        self.draws = 3 + 1 + 4 * sum(self.k)
        s = float(r.side_px)  # the vehicle's side: cars are s long, s/2 wide
        angles = np.arange(self.ANGLES) * (math.pi / self.ANGLES)
        self.p_car = int(2 * math.ceil(s * 0.56 + 1) + 1)
        self.cars = np.stack([_box(self.p_car, s, 0.5 * s, a) for a in angles])
        self.p_roof = int(2 * math.ceil(s * 1.42 + 1) + 1)
        self.roofs = np.stack([_box(self.p_roof, 2.0 * s, 1.6 * s, a) for a in angles])
        # roof ridge: a darker line along the long axis
        self.ridges = np.stack([_box(self.p_roof, 2.0 * s, 0.25 * s, a) for a in angles])
        lights = []
        for a in angles:
            c, sn = math.cos(a), math.sin(a)
            acc = np.zeros((self.p_car, self.p_car), np.float32)
            for side in (-1.0, 1.0):
                # rear corners: -0.42 s along the car, +-0.17 s across (map frame; v = -y)
                x, y = -0.42 * s, side * 0.17 * s
                du, dv = c * x - sn * y, -(sn * x + c * y)
                acc = np.maximum(acc, _disc(self.p_car, 0.16 * s + 0.25, du=du, dv=dv))
            lights.append(acc)
        self.brakes = np.stack(lights)
        self.r_car = self.p_car / 2.0
        self.r_roof = self.p_roof / 2.0
        # one column per object slot, in drawing order: cars, roofs, dark cars with brake lights
        kinds = np.repeat(np.arange(3), self.k)
        self.col_kind = kinds.astype(np.int64)
        self.col_j = np.concatenate([np.arange(k) for k in self.k]).astype(np.int64)
        size = np.array([self.p_car, self.p_roof, self.p_car])[kinds]
        self.col_radius = size / 2.0
        self.col_half = (size // 2).astype(np.int64)
        # body colours by kind and colour index (dark cars: one colour), and the second colour
        # (the roof's ridge, the brake lights; unused for red cars)
        self.palette = np.stack([RED_CAR, ROOF, np.repeat(DARK_CAR[None], 3, axis=0)])
        self.palette2 = np.stack([RED_CAR, ROOF * 0.7, np.repeat(BRAKE[None], 3, axis=0)])
        # both colours of (kind, colour index) in one row: 3 kind + ci -> (body RGB, second RGB)
        self._colours = np.concatenate([self.palette, self.palette2], axis=2).reshape(9, 6)
        self._kv = np.array(self.k, np.int64)
        # the banks with each coverage value spread over the three channels (the kernel's rows)
        self._banks3 = tuple(np.ascontiguousarray(np.repeat(b, 3, axis=2))
                             for b in (self.cars, self.roofs, self.ridges, self.brakes))
        self._k = _kernels()

    def apply(self, frame) -> None:
        """Place the block's objects in numpy (one list, image by image), stamp them in one kernel call.

        The same numbers as drawing kind by kind and slot by slot (elementwise operations
        on the same values), and per image the objects are stamped in the same order.
        """
        kk = int(self.col_kind.size)
        if kk == 0:
            return
        u = frame.draws[self.name]
        n = u.shape[0]
        lo, hi = self._lohi()
        h, w = frame.images.shape[1:3]
        counts = np.minimum((u[:, :3] * (self._kv + 1)).astype(np.int64), self._kv)  # (n, 3): per kind
        on = counts[:, self.col_kind] > self.col_j[None, :]
        near = u[:, 3] < self.p["near"]
        if self.k[0]:  # the first red car: with probability `near`, right beside the vehicle
            on[:, 0] |= near
        img, col_i = np.nonzero(on)  # image-major: each image's objects in drawing order
        if img.size == 0:
            return
        img = np.ascontiguousarray(img)  # (a strided view, but contiguous when one object: one specialization, not two)
        obj = u[:, 4:4 + 4 * kk].reshape(n, kk, 4)[img, col_i]  # (m, 4)
        veh = frame.pixels[img]
        cu, cv = obj[:, 0] * w, obj[:, 1] * h
        keep = self.r.vehicle_reach + self.col_radius * 0.75 + 0.5
        kp = keep[col_i]
        d = np.hypot(cu - veh[:, 0], cv - veh[:, 1])
        ang = np.arctan2(cv - veh[:, 1], cu - veh[:, 0])
        want = np.maximum(d, kp)
        if self.k[0]:
            by = (col_i == 0) & near[img]
            want = np.where(by, kp + 2.0 * obj[:, 0], want)
            ang = np.where(by, 2 * math.pi * obj[:, 1], ang)
        pu = np.rint(veh[:, 0] + want * np.cos(ang)).astype(np.int64)
        pv = np.rint(veh[:, 1] + want * np.sin(ang)).astype(np.int64)
        ai = np.minimum((obj[:, 2] * self.ANGLES).astype(np.int64), self.ANGLES - 1)
        ci = np.minimum((obj[:, 3] * 3).astype(np.int64), 2)
        kind = self.col_kind[col_i]
        g, o = frame.gain[img, None], frame.offset[img, None]
        both = np.clip(_jitter(self._colours[3 * kind + ci], g, o), lo, hi)  # (m, 6): body, second colour
        col, second = both[:, :3], both[:, 3:]
        half = self.col_half[col_i]
        self._k.red_objects(frame.images, img, kind, pv - half, pu - half, ai, col.astype(np.float32), second - col,
                            *self._banks3, np.float32(lo), np.float32(hi))

"""``occlusion``: tree canopies and bridges hiding part of the vehicle."""

from __future__ import annotations

import math

import numpy as np

from percopt_cli.imaging.effects._common import _disc, _Fx, _jitter, _kernels

CANOPY = np.array([38.0, 74.0, 34.0])
CONCRETE = np.array([168.0, 166.0, 160.0])
RAIL = np.array([70.0, 70.0, 74.0])


class Occlusion(_Fx):
    """Tree canopies and bridges over part of the vehicle; the label stays the true position.

    A canopy (disc of 2.2 to 3.5 vehicle half-sides, textured dark green) or a bridge (a
    concrete band with dark rails, 1.2 to 1.8 vehicle sides wide, across the whole
    image at a random angle) is placed so that its edge reaches at most ``cover * side``
    in from the vehicle's edge (:meth:`edge_px`): part of the vehicle is hidden, its
    centre never (``cover <= 0.5``).

    Until issue 13 the edge reached up to ``cover * side`` *past* the
    centre, ``e = (0.5 - u (0.5 + cover)) s``: in 41 % of the occluded images the centre
    was hidden and often nothing of the vehicle could be seen. The realistic and hard
    images changed with the fix (docs/perception-difficulty.md).
    """

    name = "occlusion"
    draws = 6
    SUB = 4  # sub-pixel positions of the canopy bank per axis

    def __init__(self, r, cfg) -> None:
        super().__init__(r, cfg)
        s = float(r.side_px)
        self.s = s
        self.radii = np.linspace(1.1 * s, 1.75 * s, 6)
        self.p_tree = int(2 * math.ceil(self.radii[-1] + 1) + 1)
        rng = np.random.default_rng(np.random.SeedSequence([r.config.texture_seed, 21]))
        q = self.SUB
        off = (np.arange(q) + 0.5) / q - 0.5  # sub-pixel centres of the bank
        self.trees = np.stack([[[_disc(self.p_tree, rad, ss=4, du=fu, dv=fv) for fu in off] for fv in off]
                               for rad in self.radii])  # (R, Q [v], Q [u], P, P)
        tex = rng.standard_normal((len(self.radii), self.p_tree, self.p_tree, 1)).astype(np.float32)
        self.tree_tex = 10.0 * tex  # leaf texture, grey levels
        p = self.p_tree
        self._tree_bank = np.ascontiguousarray(self.trees.reshape(-1, p, p))  # (R Q Q, P, P)
        self._tex = np.ascontiguousarray(self.tree_tex[..., 0])  # (R, P, P)
        self._k = _kernels()

    def edge_px(self, u: np.ndarray) -> np.ndarray:
        """Signed distance (px) from the vehicle centre to the occluder's near edge, from uniforms ``u``.

        ``e = (0.5 - u cover) s``, uniform in ``[(0.5 - cover) s, 0.5 s]``: at ``u = 0`` the
        occluder just touches the vehicle's edge (of an unrotated vehicle), and it never
        reaches the centre (``e >= 0`` for ``cover <= 0.5``).
        """
        return (0.5 - np.asarray(u, dtype=np.float64) * self.p["cover"]) * self.s

    def apply(self, frame) -> None:
        u = frame.draws[self.name]
        lo, hi = self._lohi()
        s = self.s
        edge = self.edge_px(u[:, 1])
        ang = 2 * math.pi * u[:, 2]
        tree = u[:, 0] < self.p["trees"]
        bridge = (~tree) & (u[:, 0] < self.p["trees"] + self.p["bridges"])
        idx = np.nonzero(tree)[0]
        if idx.size:
            ri = np.minimum((u[idx, 3] * len(self.radii)).astype(np.int64), len(self.radii) - 1)
            rad = self.radii[ri]
            dist = rad + edge[idx]
            cu = frame.pixels[idx, 0] + dist * np.cos(ang[idx])
            cv = frame.pixels[idx, 1] + dist * np.sin(ang[idx])
            icu, icv = np.rint(cu).astype(np.int64), np.rint(cv).astype(np.int64)
            q = self.SUB
            fu = np.clip(((cu - icu + 0.5) * q).astype(np.int64), 0, q - 1)
            fv = np.clip(((cv - icv + 0.5) * q).astype(np.int64), 0, q - 1)
            p = self.p_tree
            g, o = frame.gain[idx, None], frame.offset[idx, None]
            # the canopy colour per pixel, clip(jitter + texture * strength), is formed in the kernel
            self._k.trees(frame.images, idx, icv - p // 2, icu - p // 2, self._tree_bank, (ri * q + fv) * q + fu,
                          ri, self._tex, _jitter(CANOPY[None], g, o), 1.0 - 0.5 * (u[idx, 4] > 0.5),
                          np.float32(lo), np.float32(hi), float(lo), float(hi))
        idx = np.nonzero(bridge)[0]
        if idx.size:
            width = s * (1.2 + 0.6 * u[idx, 3])
            nrm = np.stack([np.cos(ang[idx]), np.sin(ang[idx])], axis=-1)
            centre = frame.pixels[idx] + (width / 2 + edge[idx])[:, None] * nrm
            g, o = frame.gain[idx, None], frame.offset[idx, None]
            # per pixel: d = (u - centre) . nrm, coverage and rail weight from |d| (see the kernel)
            self._k.bridges(frame.images, idx, np.ascontiguousarray(centre[:, 0]), np.ascontiguousarray(centre[:, 1]),
                            np.ascontiguousarray(nrm[:, 0]), np.ascontiguousarray(nrm[:, 1]),
                            (width / 2).astype(np.float32), _jitter(CONCRETE[None], g, o), _jitter(RAIL[None], g, o),
                            np.float32(lo), np.float32(hi))

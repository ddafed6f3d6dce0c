"""The effects' pixel work in vectorized numpy: the reference the compiled kernels are checked against.

tests/test_effects.py checks that each compiled effect (imaging/fx_kernels.py, per-pixel
numba loops) draws exactly these bytes (or, where documented, within one grey level). It is
the numpy formulation the kernels replaced, frozen: it imports nothing from percopt_cli (the
colours are restated below), so a change to the effects' code or constants cannot change the
reference with it. Its inputs are the effects' own per-image decisions (places, masks, banks:
numpy in imaging/effects/), taken from the effect object passed as ``self``; what it checks
is the blending.
"""

from __future__ import annotations

import math

import numpy as np

# The effects' colours, as written in their modules (restated here, not imported: a changed colour must fail)
RED_CAR = np.array([[205, 28, 32], [225, 40, 36], [185, 22, 30]], np.float64)
ROOF = np.array([[190, 62, 46], [205, 40, 36], [165, 48, 40]], np.float64)
DARK_CAR = np.array([42.0, 44.0, 50.0])
BRAKE = np.array([250.0, 24.0, 20.0])
CANOPY = np.array([38.0, 74.0, 34.0])
CONCRETE = np.array([168.0, 166.0, 160.0])
RAIL = np.array([70.0, 70.0, 74.0])
WHITE = np.array([244.0, 244.0, 240.0])

__all__ = ["red_objects", "marked_vehicle", "occlusion", "shadows", "white_balance_fx", "tilt", "sensor_noise_fx",
           "stamp", "smeared_coverage", "lookup", "white_balance", "apply_shadows", "sensor_noise_split", "warp",
           "APPLY"]


def _jitter(colour: np.ndarray, gain: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Contrast ``gain`` around mid-grey and brightness ``offset``, as the background's."""
    return gain * (colour - 128.0) + 128.0 + offset


def _shift_patches(alpha: np.ndarray, dr: np.ndarray, dc: np.ndarray) -> np.ndarray:
    """Patches ``(m, P, P, ...)`` re-read from an origin moved by ``(dr, dc)`` (zeros outside)."""
    m, p = alpha.shape[:2]
    padded = np.zeros((m, 3 * p, 3 * p) + alpha.shape[3:], alpha.dtype)
    padded[:, p:2 * p, p:2 * p] = alpha
    k = np.arange(p)
    rows = np.clip(p + dr[:, None] + k[None, :], 0, 3 * p - 1)
    cols = np.clip(p + dc[:, None] + k[None, :], 0, 3 * p - 1)
    return padded[np.arange(m)[:, None, None], rows[:, :, None], cols[:, None, :]]


def stamp(images: np.ndarray, img: np.ndarray, row0: np.ndarray, col0: np.ndarray, alpha: np.ndarray,
          colour: np.ndarray, extra: np.ndarray | None = None, lo: float = 0.0, hi: float = 255.0) -> None:
    """Blend square patches into images in place: ``x <- x + alpha (colour - x) + extra``.

    Parameters
    ----------
    images : (n, H, W, 3) uint8, C-contiguous.
    img : (m,) image of each patch; row0, col0 : (m,) its top-left pixel (parts outside
        the image are dropped; ``P <= min(H, W)``).
    alpha : (m, P, P) coverage in [0, 1]; colour : (m, 3) or (m, P, P, 3).
    extra : optional (m, P, P, 3) term added after the blend (a second layer already
        multiplied by its coverage); the result is clipped to ``[lo, hi]`` and rounded.
    """
    n, h, w, _ = images.shape
    p = alpha.shape[1]
    if img.size == 0:
        return
    r0 = np.clip(row0, 0, h - p)
    c0 = np.clip(col0, 0, w - p)
    moved = (r0 != row0) | (c0 != col0)
    colour = np.asarray(colour, np.float32)
    if moved.any():
        dr, dc = (r0 - row0)[moved], (c0 - col0)[moved]
        alpha = alpha.copy()
        alpha[moved] = _shift_patches(alpha[moved], dr, dc)
        if colour.ndim == 4:
            colour = colour.copy()
            colour[moved] = _shift_patches(colour[moved], dr, dc)
        if extra is not None:
            extra = extra.copy()
            extra[moved] = _shift_patches(extra[moved], dr, dc)
    s0, s1, s2, s3 = images.strides
    win = np.lib.stride_tricks.as_strided(images, shape=(n, h, w - p + 1, p, 3), strides=(s0, s1, s2, s2, s3))
    rows = r0[:, None] + np.arange(p)[None, :]
    key = (img[:, None], rows, c0[:, None])
    x = win[key].astype(np.float32)  # (m, P, P, 3)
    c = colour[:, None, None, :] if colour.ndim == 2 else colour
    x += alpha[..., None] * (c - x)
    if extra is not None:
        x += extra
    np.clip(x, lo, hi, out=x)
    x += 0.5
    win[key] = x.astype(np.uint8)


def lookup(self, pixels: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``alpha (n, P, P)`` and the patch origin ``row0, col0 (n,)`` for centres ``pixels (n, 2)``."""
    q = self.q
    u, v = pixels[:, 0], pixels[:, 1]
    iu, iv = np.floor(u), np.floor(v)
    fu, fv = (u - iu) * q, (v - iv) * q
    qu, qv = np.minimum(fu.astype(np.int64), q - 1), np.minimum(fv.astype(np.int64), q - 1)
    wu = (fu - qu).astype(np.float32)[:, None, None]
    wv = (fv - qv).astype(np.float32)[:, None, None]
    ang = np.mod(np.asarray(theta, dtype=np.float64), 0.5 * math.pi) * (self.a / (0.5 * math.pi))
    ai = np.rint(ang).astype(np.int64) % self.a
    base = (qu * (q + 1) + qv) * self.a + ai
    t = self.table
    du, dv = (q + 1) * self.a, self.a
    alpha = (t[base] * (1 - wv) + t[base + dv] * wv) * (1 - wu) + (t[base + du] * (1 - wv) + t[base + du + dv] * wv) * wu
    return alpha, iv.astype(np.int64) + self.k_min, iu.astype(np.int64) + self.k_min


def smeared_coverage(cov, pixels: np.ndarray, theta: np.ndarray, length: np.ndarray,
                     taps: int = 5, pad: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coverage of the square averaged over ``taps`` positions along the heading (motion blur).

    ``alpha = (1/T) sum_j cov(x + t_j L d)``, ``t_j`` evenly spaced in ``[-1/2, 1/2]``, ``d =
    (cos theta, -sin theta)`` in pixels: a box smear of length ``L`` centred on the true
    position, so the smeared coverage keeps the square's area and centroid. Returns
    ``alpha (n, P + 2 pad, P + 2 pad)`` and its origin; ``pad >= ceil(max L / 2)``.
    """
    n = pixels.shape[0]
    p = cov.patch
    big = p + 2 * pad
    iu, iv = np.floor(pixels[:, 0]).astype(np.int64), np.floor(pixels[:, 1]).astype(np.int64)
    row0, col0 = iv + cov.k_min - pad, iu + cov.k_min - pad
    out = np.zeros(n * big * big, np.float32)
    d = np.stack([np.cos(theta), -np.sin(theta)], axis=-1)
    ts = [0.0] if taps <= 1 else list(np.linspace(-0.5, 0.5, taps))
    grid = (np.arange(p)[:, None] * big + np.arange(p)[None, :]).ravel()
    base = np.arange(n) * (big * big)
    for t in ts:
        a, r0, c0 = lookup(cov, pixels + (t * length)[:, None] * d, theta)
        idx = (base + (r0 - row0) * big + (c0 - col0))[:, None] + grid[None, :]
        out[idx] += a.reshape(n, -1)  # one tap: no index repeats
    out = out.reshape(n, big, big)
    out *= 1.0 / len(ts)
    return out, row0, col0


def white_balance(images: np.ndarray, gains: np.ndarray, lo: int = 0, hi: int = 255) -> None:
    """Per-image, per-channel gains ``x <- clip(round(g_c x), lo, hi)`` in place (one lookup table per image).

    Parameters
    ----------
    images : (n, H, W, 3) uint8; gains : (n, 3) exposure x white-balance gains.
    """
    import cv2

    lut = np.clip(np.rint(np.arange(256, dtype=np.float32)[None, :, None] * gains[:, None, :].astype(np.float32)),
                  lo, hi).astype(np.uint8)
    for i in range(images.shape[0]):  # one C call per image: cheaper than any numpy pass over the block
        cv2.LUT(images[i], lut[i][:, None, :], dst=images[i])


def apply_shadows(images: np.ndarray, masks: np.ndarray, lo: int = 0) -> None:
    """Darken images in place by multiplicative masks: ``x <- max(round(x m / 255), lo)``.

    Parameters
    ----------
    images : (n, H, W, 3) uint8; masks : (n, H, W, 3) uint8, 255 meaning no shade.
    """
    import cv2

    n = images.shape[0]
    flat = images.reshape(n, -1)
    cv2.multiply(flat, masks.reshape(n, -1), dst=flat, scale=1.0 / 255.0)
    if lo:
        cv2.max(flat, lo, dst=flat)


def sensor_noise(images: np.ndarray, z16: np.ndarray, read: float, shot: float) -> None:
    """Signal-dependent noise in place: ``x <- clip(x + round(sigma(x) z), 0, 255)``, ``sigma^2 = read^2 + shot x``.

    The variance ``read^2 + shot x`` is the usual Poisson-Gaussian model of a photodiode
    (shot noise proportional to the signal, read noise constant). ``z16 (n, H, W, 3)``
    int16 are standard normal samples times 16 (|z| <= 4); see :func:`sensor_noise_split`,
    which this calls with ``z16`` split into its positive and negative parts.
    """
    z = np.asarray(z16)
    sensor_noise_split(images, np.clip(z, 0, 255).astype(np.uint8), np.clip(-z, 0, 255).astype(np.uint8), read, shot)


def sensor_noise_split(images: np.ndarray, zpos: np.ndarray, zneg: np.ndarray, read: float, shot: float) -> None:
    """:func:`sensor_noise` with ``16 z`` given as ``zpos = max(16 z, 0)``, ``zneg = max(-16 z, 0)`` (uint8).

    ``sigma`` is tabulated per grey level in 1/16 grey levels (``cv2.LUT``), so ``|sigma z|
    = (16 sigma)(16 |z|) / 256``; then ``x <- (x + round(sigma zpos)) - round(sigma zneg)``
    with saturating uint8 arithmetic: five OpenCV passes over the whole chunk, all in
    uint8 (only one of the two parts is non-zero per sample, so this is exactly
    ``clip(x + round(sigma z), 0, 255)``).
    """
    import cv2

    n = images.shape[0]
    sigma = np.sqrt(read * read + shot * np.arange(256, dtype=np.float64))
    lut = np.clip(np.rint(16.0 * sigma), 0, 255).astype(np.uint8)
    flat = images.reshape(n, -1)
    sig = cv2.LUT(flat, lut)
    up = cv2.multiply(sig, zpos.reshape(n, -1), scale=1.0 / 256.0)
    down = cv2.multiply(sig, zneg.reshape(n, -1), scale=1.0 / 256.0)
    cv2.add(flat, up, dst=flat)
    cv2.subtract(flat, down, dst=flat)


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


# --------------------------------------------------------------------------- effects


def _places(self, u: np.ndarray, frame, radius: float, near: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Object centres (integer pixels) from uniforms ``u (m, 2)``, kept off the vehicle."""
    h, w = frame.images.shape[1:3]
    veh = frame.pixels
    cu, cv = u[:, 0] * w, u[:, 1] * h
    keep = self.r.vehicle_reach + radius * 0.75 + 0.5
    d = np.hypot(cu - veh[:, 0], cv - veh[:, 1])
    ang = np.arctan2(cv - veh[:, 1], cu - veh[:, 0])
    want = np.maximum(d, keep)
    if near is not None:
        want = np.where(near, keep + 2.0 * u[:, 0], want)
        ang = np.where(near, 2 * math.pi * u[:, 1], ang)
    cu = veh[:, 0] + want * np.cos(ang)
    cv = veh[:, 1] + want * np.sin(ang)
    return np.rint(cu).astype(np.int64), np.rint(cv).astype(np.int64)


def red_objects(self, frame) -> None:
    u = frame.draws[self.name]
    lo, hi = self._lohi()
    counts = [np.minimum((u[:, i] * (k + 1)).astype(np.int64), k) for i, k in enumerate(self.k)]
    near = u[:, 3] < self.p["near"]
    c = 4
    kinds = (("car", self.cars, self.p_car), ("roof", self.roofs, self.p_roof), ("brake", self.brakes, self.p_car))
    for kind_i, (kind, bank, p) in enumerate(kinds):
        for j in range(self.k[kind_i]):
            uu = u[:, c:c + 4]
            c += 4
            first_car = kind == "car" and j == 0
            on = np.nonzero((counts[kind_i] > j) | (near if first_car else False))[0]
            if on.size == 0:
                continue
            place_near = near[on] if first_car else None
            # frame.pixels of the selected images
            sub = _Sub(frame, on)
            cu, cv = _places(self, uu[on, :2], sub, p / 2.0, place_near)
            ai = np.minimum((uu[on, 2] * self.ANGLES).astype(np.int64), self.ANGLES - 1)
            ci = np.minimum((uu[on, 3] * 3).astype(np.int64), 2)
            g, o = frame.gain[on, None], frame.offset[on, None]
            half = p // 2
            if kind == "car":
                col = np.clip(_jitter(RED_CAR[ci], g, o), lo, hi)
                stamp(frame.images, on, cv - half, cu - half, bank[ai], col, lo=lo, hi=hi)
            elif kind == "roof":
                col = np.clip(_jitter(ROOF[ci], g, o), lo, hi)
                ridge = np.clip(_jitter(ROOF[ci] * 0.7, g, o), lo, hi)
                extra = self.ridges[ai][..., None] * (ridge - col)[:, None, None, :]
                stamp(frame.images, on, cv - half, cu - half, bank[ai], col, extra=extra.astype(np.float32),
                      lo=lo, hi=hi)
            else:
                body = np.clip(_jitter(DARK_CAR[None], g, o), lo, hi)
                light = np.clip(_jitter(BRAKE[None], g, o), lo, hi)
                extra = self.brakes[ai][..., None] * (light - body)[:, None, None, :]
                stamp(frame.images, on, cv - half, cu - half, self.cars[ai], body, extra=extra.astype(np.float32),
                      lo=lo, hi=hi)


class _Sub:
    """The rows ``idx`` of a frame (pixels, theta, images' shape) for placement."""

    def __init__(self, frame, idx: np.ndarray) -> None:
        self.images = frame.images
        self.pixels = frame.pixels[idx]
        self.theta = frame.theta[idx]


def marked_vehicle(self, frame) -> None:
    n = frame.n
    lo, hi = self._lohi()
    if frame.clean or not self.draws:
        length = np.zeros(n)
    else:
        length = frame.draws[self.name][:, 0] * self.max_px
    taps = 5 if self.max_px > 0 else 1
    a_body, row0, col0 = smeared_coverage(self.body, frame.pixels, frame.theta, length, taps, self.pad)
    red = np.clip(_jitter(self.colour[None], frame.gain[:, None], frame.offset[:, None]), lo, hi)
    extra = None
    if self.mark is not None:
        # the same origin: pad the smaller square's patch to the body's
        extra_pad = self.pad + (self.body.patch - self.mark.patch) // 2
        a_mark, r1, c1 = smeared_coverage(self.mark, frame.pixels, frame.theta, length, taps, extra_pad)
        big = a_body.shape[1]
        if a_mark.shape[1] != big or np.any(r1 != row0) or np.any(c1 != col0):
            a_mark = _align(a_mark, r1 - row0, c1 - col0, big)
        white = np.clip(_jitter(WHITE[None], frame.gain[:, None], frame.offset[:, None]), lo, hi)
        extra = (a_mark[..., None] * (white - red)[:, None, None, :]).astype(np.float32)
    stamp(frame.images, np.arange(n), row0, col0, a_body, red, extra=extra, lo=lo, hi=hi)


def _align(a: np.ndarray, dr: np.ndarray, dc: np.ndarray, size: int) -> np.ndarray:
    """Patches ``a (n, p, p)`` with origin offsets ``(dr, dc)`` placed into ``(n, size, size)`` patches."""
    n, p, _ = a.shape
    out = np.zeros((n, size + 2 * p, size + 2 * p), a.dtype)
    k = np.arange(p)
    rr = (dr + p)[:, None, None] + k[None, :, None]
    cc = (dc + p)[:, None, None] + k[None, None, :]
    out[np.arange(n)[:, None, None], rr, cc] = a
    return out[:, p:p + size, p:p + size]


def occlusion(self, frame) -> None:
    u = frame.draws[self.name]
    lo, hi = self._lohi()
    s = self.s
    # the edge's place is a decision, not pixels: it follows the renderer (fixed in issue 13, the
    # centre was hidden before); the pixels below are the frozen reference the kernels match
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
        alpha = self.trees[ri, fv, fu]
        g, o = frame.gain[idx, None], frame.offset[idx, None]
        col = _jitter(CANOPY[None], g, o)[:, None, None, :] + self.tree_tex[ri] * (1.0 - 0.5 * (u[idx, 4] > 0.5))[:, None, None, None]
        col = np.clip(col, lo, hi).astype(np.float32)
        stamp(frame.images, idx, icv - p // 2, icu - p // 2, alpha, col, lo=lo, hi=hi)
    idx = np.nonzero(bridge)[0]
    if idx.size:
        h, w = frame.images.shape[1:3]
        width = s * (1.2 + 0.6 * u[idx, 3])
        nrm = np.stack([np.cos(ang[idx]), np.sin(ang[idx])], axis=-1)
        centre = frame.pixels[idx] + (width / 2 + edge[idx])[:, None] * nrm
        vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
        d = (uu[None] - centre[:, 0, None, None]) * nrm[:, 0, None, None] + \
            (vv[None] - centre[:, 1, None, None]) * nrm[:, 1, None, None]
        half = (width / 2)[:, None, None].astype(np.float32)
        alpha = np.clip(half + 0.5 - np.abs(d), 0.0, 1.0)
        rail = np.clip(np.abs(d) - (half - 1.0) + 0.5, 0.0, 1.0)[..., None]
        g, o = frame.gain[idx, None], frame.offset[idx, None]
        conc = _jitter(CONCRETE[None], g, o)[:, None, None, :]
        rl = _jitter(RAIL[None], g, o)[:, None, None, :]
        col = (conc + rail * (rl - conc)).astype(np.float32)
        x = frame.images[idx].astype(np.float32)
        x += alpha[..., None] * (col - x)
        np.clip(x, lo, hi, out=x)
        x += 0.5
        frame.images[idx] = x.astype(np.uint8)


def shadows(self, frame) -> None:
    u = frame.draws[self.name]
    k = np.minimum((u[:, 1] * self.BANK).astype(np.int64), self.BANK - 1)
    k[u[:, 0] >= self.p["probability"]] = self.BANK  # the identity mask: x * 255 / 255 = x exactly
    apply_shadows(frame.images, self.masks[k], lo=self._lohi()[0])


def white_balance_fx(self, frame) -> None:
    u = frame.draws[self.name]
    e = 2.0 ** (self.p["exposure"] * (2 * u[:, 0] - 1))
    b = self.p["balance"]
    gains = np.stack([e * (1 + b * (2 * u[:, 1] - 1)), e, e * (1 + b * (2 * u[:, 2] - 1))], axis=-1)
    lo, hi = self._lohi()
    white_balance(frame.images, gains, lo, hi)


def tilt(self, frame) -> None:
    warp(frame.images, self.map_u, self.map_v)


def sensor_noise_fx(self, frame) -> None:
    off = (frame.draws[self.name][:, 0] * self.span).astype(np.int64)
    sensor_noise_split(frame.images, self.win_pos[off], self.win_neg[off], float(self.p["read"]),
                       float(self.p["shot"]))


APPLY = {
    "red_objects": red_objects,
    "marked_vehicle": marked_vehicle,
    "occlusion": occlusion,
    "shadows": shadows,
    "white_balance": white_balance_fx,
    "tilt": tilt,
    "sensor_noise": sensor_noise_fx,
}
"""Pipeline name -> the old ``apply(self, frame)`` (``self``: the effect object of effects.py)."""

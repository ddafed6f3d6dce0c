"""Harder images for q(x): the ``realistic`` and ``hard`` difficulty presets and their effects.

The paper's images (one red square on a green and grey background) are so easy that a
colour threshold and a centroid (:mod:`percopt_cli.perception.centroid`) locate the vehicle
as well as a network. The effects here make the colour cue unreliable while keeping the
vehicle identifiable, each one switchable alone and seeded:

============== ================================================================ =========
name           what it draws                                                    stage
============== ================================================================ =========
red_objects    parked red cars, red roofs, dark cars with lit brake lights      scene
marking        a white square on the vehicle's roof (the vehicle's signature)   vehicle
motion_blur    the vehicle smeared along its heading (static camera)            vehicle
occlusion      tree canopies and bridges hiding part of the vehicle             scene
shadows        long cast shadows of a low sun                                   light
tilt           a slightly tilted camera (fixed perspective warp)                optics
white_balance  exposure and white-balance shifts per image                      light
sensor_noise   signal-dependent (shot + read) noise, saturating                 sensor
jpeg           JPEG's lossy path per image (OpenCV, libjpeg-turbo)             codec
============== ================================================================ =========

They run inside :class:`percopt_cli.imaging.render.Renderer`'s pipeline with the effects of the
``paper`` preset (``background, distractors, vehicle, blur, noise``), in the fixed order
of :data:`ORDER`; ``marking`` and ``motion_blur`` change how the vehicle is drawn
(:class:`MarkedVehicle` replaces the plain vehicle). :func:`resolve` turns
``render.difficulty`` and ``render.effects`` into the pipeline: a preset is a table
(:data:`PRESETS`) of effect -> parameters; ``render.effects.NAME`` is ``false`` (off),
``true`` (on, the preset's or the default parameters) or a mapping of parameters (on,
merged over the preset's). With every effect of this module off, the pipeline is exactly
the ``paper`` one, so the images are byte-for-byte the paper's.

Randomness: every effect draws its uniforms from the renderer's per-image row
(``frame.draws[name]``), so an image's effects are a function of its row only. Fixed
scene content (shadow masks, tree and roof shapes, the perspective map) comes from
``render.texture_seed``. Labels are never touched: occlusion hides part of the vehicle,
the label stays the true state.

Every function here is batched on the leading axis and works on ``uint8`` images
``(n, H, W, 3)`` in place or returns new arrays; nothing prints.

Speed: each effect's per-object decisions (places, headings, colours, which mask) are
numpy on ``(n,)`` or ``(n, k)`` arrays; its pixel work is one compiled call per block
(:mod:`percopt_cli.imaging.fx_kernels`, numba, imported when an effect is built) that loops over
the images and the pixels they touch, with no block-sized temporary. The kernels repeat
the numpy formulation operation for operation (float32 blends, float64 where numpy
promoted, round-half-even), so the images are byte for byte those of the numpy code they
replaced (kept in tests/fx_reference.py and compared on random and real images).
:func:`stamp` and :func:`smeared_coverage` remain the numpy statement of the blends the
kernels perform.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from percopt_cli.core.errors import ConfigError

__all__ = [
    "ORDER",
    "PAPER",
    "DEFAULTS",
    "PRESETS",
    "EFFECTS",
    "ResolvedEffects",
    "resolve",
    "stamp",
    "jpeg",
    "white_balance",
    "sensor_noise",
    "sensor_noise_split",
    "apply_shadows",
    "photometric",
    "draw_photometric",
    "PHOTO_SLOTS",
    "SquareCoverage",
]

PAPER = ("background", "distractors", "vehicle", "blur", "noise")
"""The paper preset's pipeline (render.py's effects)."""

ORDER = (
    "background", "distractors", "red_objects", "vehicle", "occlusion", "shadows", "tilt",
    "white_balance", "blur", "noise", "sensor_noise", "jpeg",
)
"""Pipeline order; ``marking`` and ``motion_blur`` are properties of the ``vehicle`` stage."""

VEHICLE_SWITCHES = ("marking", "motion_blur")

# Parameters of each effect when it is on: name -> (default, minimum, maximum, kind).
SPEC: dict[str, dict[str, tuple[float, float, float, type]]] = {
    "red_objects": {
        "cars": (2, 0, 16, int),          # max parked red cars per image
        "roofs": (1, 0, 8, int),          # max red roofs per image
        "brake_lights": (1, 0, 8, int),   # max dark cars with lit brake lights per image
        "near": (0.3, 0.0, 1.0, float),   # probability that one red car is parked next to the vehicle
    },
    "marking": {
        "size": (0.5, 0.2, 0.8, float),   # side of the white roof square, fraction of the vehicle side
    },
    "motion_blur": {
        "max_px": (1.5, 0.0, 8.0, float),  # longest smear along the heading, pixels (uniform in [0, max])
    },
    "occlusion": {
        "trees": (0.15, 0.0, 1.0, float),    # probability of a canopy over part of the vehicle
        "bridges": (0.05, 0.0, 1.0, float),  # probability of a bridge over part of the vehicle
        "cover": (0.35, 0.0, 0.5, float),    # how far an occluder's edge reaches in from the vehicle's edge,
                                             # fraction of the side (<= 0.5: never past the centre)
    },
    "shadows": {
        "probability": (0.5, 0.0, 1.0, float),  # fraction of images in the shade of a low sun
        "strength": (0.35, 0.0, 0.9, float),    # darkening inside a shadow (0: none, 1: black)
        "length_px": (10.0, 1.0, 64.0, float),  # mean shadow length, pixels
    },
    "tilt": {
        "degrees": (3.0, 0.0, 15.0, float),          # tilt of the optical axis from the vertical
        "azimuth_degrees": (30.0, -360.0, 360.0, float),  # direction of the tilt, from +a towards +b
    },
    "white_balance": {
        "exposure": (0.25, 0.0, 1.0, float),  # exposure change up to +-this many stops
        "balance": (0.06, 0.0, 0.5, float),   # red and blue channel gain change up to +-this fraction
    },
    "sensor_noise": {
        "read": (1.5, 0.0, 32.0, float),  # read-noise standard deviation, grey levels
        "shot": (0.15, 0.0, 4.0, float),  # shot-noise variance per grey level (var = read^2 + shot * x)
    },
    "jpeg": {
        "quality": (70, 1, 100, int),  # JPEG quality (IJG scale, 4:2:0 chroma)
    },
}

DEFAULTS: dict[str, dict[str, Any]] = {name: {k: v[0] for k, v in spec.items()} for name, spec in SPEC.items()}

PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {},
    "realistic": {
        "red_objects": {},
        "marking": {},
        "motion_blur": {},
        "occlusion": {},
        "shadows": {},
        "white_balance": {},
        "sensor_noise": {},
        "jpeg": {},
    },
    "hard": {
        "red_objects": {"cars": 4, "roofs": 2, "brake_lights": 2, "near": 0.7},
        "marking": {"size": 0.7},  # issue 13: at 0.5 the vehicle vanished in deep shade (docs/perception-difficulty.md)
        "motion_blur": {"max_px": 2.5},
        "occlusion": {"trees": 0.3, "bridges": 0.1, "cover": 0.4},
        "shadows": {"probability": 0.7, "strength": 0.5, "length_px": 14.0},
        "white_balance": {"exposure": 0.5, "balance": 0.12},
        "sensor_noise": {"read": 3.0, "shot": 0.4},
        "jpeg": {"quality": 70},  # issue 13: at 40 too little of the vehicle's red survived (the same doc)
    },
}
"""Difficulty -> {effect: parameter overrides of :data:`DEFAULTS`} (absent: off). ``tilt``
is in no preset: a tilted camera is a property of the set-up, asked for in the config."""


@dataclass(frozen=True)
class ResolvedEffects:
    """The pipeline a render config asks for: effect names in order and their parameters."""

    names: tuple[str, ...]
    params: dict[str, dict[str, Any]]

    @property
    def vehicle(self) -> str:
        """The vehicle stage: ``'vehicle'`` (the paper's) or ``'marked_vehicle'``."""
        return "marked_vehicle" if "marked_vehicle" in self.names else "vehicle"


def _check_params(name: str, given: dict[str, Any]) -> dict[str, Any]:
    spec = SPEC[name]
    problems = []
    out = {}
    for key, value in given.items():
        where = f"render.effects.{name}.{key}"
        if key not in spec:
            problems.append(f"{where}: unknown parameter; expected one of {', '.join(spec)}")
            continue
        _, lo, hi, kind = spec[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (kind is int and value != int(value)):
            problems.append(f"{where}: must be {'an integer' if kind is int else 'a number'} (got {value!r})")
            continue
        if not (lo <= value <= hi) or not math.isfinite(value):
            problems.append(f"{where}: must be in [{lo}, {hi}] (got {value!r})")
            continue
        out[key] = kind(value)
    if problems:
        raise ConfigError(*problems)
    return out


def resolve(difficulty: str, overrides: dict[str, Any] | None = None) -> ResolvedEffects:
    """The effect pipeline of ``render.difficulty`` with ``render.effects`` applied.

    Parameters
    ----------
    difficulty : ``paper``, ``realistic`` or ``hard`` (a key of :data:`PRESETS`).
    overrides : ``render.effects``: effect name -> ``true`` / ``false`` / a mapping of
        parameters. The paper's effects (``distractors``, ``blur``, ``noise``) take
        ``true`` / ``false`` only; ``background`` and ``vehicle`` cannot be switched off.

    Returns
    -------
    ResolvedEffects
        Names in :data:`ORDER` (``vehicle`` becomes ``marked_vehicle`` when ``marking``
        or ``motion_blur`` is on) and the merged parameters of every effect that is on.

    Raises
    ------
    ConfigError
        Unknown difficulty, effect or parameter; a value of the wrong type or range.
    """
    if difficulty not in PRESETS:
        raise ConfigError(f"render.difficulty: unknown preset {difficulty!r}; use one of {', '.join(PRESETS)}")
    on: dict[str, dict[str, Any]] = {k: {**DEFAULTS[k], **v} for k, v in PRESETS[difficulty].items()}
    paper_on = {k: True for k in PAPER}
    problems: list[str] = []
    known = [*PAPER, *SPEC]
    for key, value in (overrides or {}).items():
        where = f"render.effects.{key}"
        if key not in known:
            problems.append(f"{where}: unknown effect; expected one of {', '.join(known)}")
        elif key in PAPER:
            if not isinstance(value, bool):
                problems.append(f"{where}: must be true or false (got {value!r})")
            elif key in ("background", "vehicle") and not value:
                problems.append(f"{where}: the {key} cannot be switched off")
            else:
                paper_on[key] = value
        elif value is False or value is None:
            on.pop(key, None)
        elif value is True:
            on.setdefault(key, dict(DEFAULTS[key]))
        elif isinstance(value, dict):
            try:
                on[key] = {**on.get(key, DEFAULTS[key]), **_check_params(key, value)}
            except ConfigError as exc:
                problems.extend(exc.problems)
        else:
            problems.append(f"{where}: must be true, false or a mapping of parameters (got {value!r})")
    if problems:
        raise ConfigError(*problems)
    names = []
    for nm in ORDER:
        if nm == "vehicle":
            names.append("marked_vehicle" if any(s in on for s in VEHICLE_SWITCHES) else "vehicle")
        elif nm in PAPER:
            if paper_on[nm]:
                names.append(nm)
        elif nm in on:
            names.append(nm)
    if "marked_vehicle" in names:
        on["marked_vehicle"] = {"marking": on.get("marking"), "motion_blur": on.get("motion_blur")}
    return ResolvedEffects(names=tuple(names), params=on)


# --------------------------------------------------------------------------- pure functions
def _kernels():
    """:mod:`percopt_cli.imaging.fx_kernels`, imported on first use (numba is not loaded for config-only commands)."""
    from percopt_cli.imaging import fx_kernels

    return fx_kernels


def _c_flat(images: np.ndarray) -> np.ndarray:
    """``images (n, ...)`` as a C-contiguous ``(n, B)`` view (the kernels write through it)."""
    if not images.flags.c_contiguous:
        raise ValueError("images must be C-contiguous")
    return images.reshape(images.shape[0], -1)


#: argument order of :func:`percopt_cli.imaging.fx_kernels.photometric`, by photometric slot (fixed order:
#: the pipeline order of :data:`ORDER`; ``noise`` is render.py's paper noise). An absent slot's first
#: argument is None (the kernel is compiled per set of stages), the others are placeholders.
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


def _grid(p: int, ss: int) -> tuple[np.ndarray, np.ndarray]:
    """Supersample offsets ``(p*ss, p*ss)`` (u right, v down) from the centre of a ``p x p`` patch."""
    o = (np.arange(ss) + 0.5) / ss - 0.5
    g = (np.arange(p)[:, None] + o[None, :]).ravel() - (p - 1) / 2
    return np.meshgrid(g, g)


def _box(p: int, length: float, width: float, angle: float, ss: int = 6, du: float = 0.0, dv: float = 0.0) -> np.ndarray:
    """Coverage ``(p, p)`` of a rectangle (long side ``length`` at ``angle`` from +u, counter-clockwise
    as seen on the map) centred at ``(du, dv)`` from the patch centre."""
    uu, vv = _grid(p, ss)
    uu, vv = uu - du, vv - dv
    c, s = math.cos(angle), math.sin(angle)
    x = c * uu - s * vv  # the map's y is -v
    y = -s * uu - c * vv
    inside = (np.abs(x) <= length / 2) & (np.abs(y) <= width / 2)
    return inside.reshape(p, ss, p, ss).mean(axis=(1, 3)).astype(np.float32)


def _disc(p: int, radius: float, ss: int = 6, du: float = 0.0, dv: float = 0.0) -> np.ndarray:
    uu, vv = _grid(p, ss)
    inside = np.hypot(uu - du, vv - dv) <= radius
    return inside.reshape(p, ss, p, ss).mean(axis=(1, 3)).astype(np.float32)


@functools.lru_cache(maxsize=8)
def coverage_table(side: float, offsets: int = 16, angles: int = 32) -> tuple[np.ndarray, int, int]:
    """The coverage table of :class:`SquareCoverage`: ``(table, k_min, patch)``, built once per process and size.

    ``table ((offsets + 1)^2 * angles, P, P)`` float32: row ``(qu (offsets + 1) + qv)
    angles + a`` is the square at the sub-pixel offset ``(qu, qv) / offsets`` and heading
    ``a`` of ``angles`` per quarter turn, its patch's top-left pixel ``k_min`` from the
    centre's pixel on each axis. The table is shared by every renderer of this process
    that asks for the same square (the vehicle's own table and the marked vehicle's body
    are one): read it, never write it. It is not flagged read-only, because numba types
    a read-only array apart and every kernel taking it would compile a second
    specialization.
    """
    e = side / math.sqrt(2.0) + 1.0
    k_min = -int(math.floor(e))
    p = 2 * int(math.floor(e)) + 2
    q, a = offsets, angles
    m = int(np.clip(round(side * 4), 8, 64))
    s = ((np.arange(m) + 0.5) / m - 0.5) * side
    sx, sy = (g.ravel() for g in np.meshgrid(s, s))
    phi = np.arange(a) * (0.5 * math.pi / a)
    c, sn = np.cos(phi)[:, None], np.sin(phi)[:, None]
    du = c * sx - sn * sy  # (A, M*M): u east, v south
    dv = -(sn * sx + c * sy)
    f = np.arange(q + 1) / q
    cfg = np.arange((q + 1) * a).reshape(q + 1, a, 1)
    w_pt = side * side / (m * m)
    acc = np.zeros(((q + 1) * (q + 1) * a, p * p))
    for iu in range(q + 1):  # one u offset at a time: a 17th of the memory of all at once, the same sums
        pu = np.broadcast_to((f[iu] - k_min) + du[None], (q + 1, a, m * m))  # (Q+1 [v], A, M*M) in patch coordinates
        pv = (f[:, None, None] - k_min) + dv[None]
        u0, v0 = np.floor(pu), np.floor(pv)
        wu, wv = pu - u0, pv - v0
        u0, v0 = u0.astype(np.int64), v0.astype(np.int64)
        part = np.zeros((q + 1) * a * p * p)
        for dy, wy in ((0, 1 - wv), (1, wv)):
            for dx, wx in ((0, 1 - wu), (1, wu)):
                bins = (cfg * p + (v0 + dy)) * p + (u0 + dx)
                part += np.bincount(bins.ravel(), (wx * wy).ravel() * w_pt, minlength=part.size)
        acc[iu * (q + 1) * a:(iu + 1) * (q + 1) * a] = part.reshape(-1, p * p)
    return np.clip(acc.reshape(-1, p, p), 0.0, 1.0).astype(np.float32), k_min, p


class SquareCoverage:
    """Tent-filtered coverage of a square of side ``side`` px, tabulated over sub-pixel offsets and headings.

    The same construction as the paper's vehicle (render.py): a grid of point masses
    filling the square, splatted bilinearly (the tent filter), so every coverage map has
    exactly the square's area and centroid. ``lookup`` is bilinear in the sub-pixel
    offset and nearest of ``angles`` per quarter turn in the heading.
    """

    def __init__(self, side: float, offsets: int = 16, angles: int = 32) -> None:
        self.side, self.q, self.a = float(side), int(offsets), int(angles)
        self.table, self.k_min, self.patch = coverage_table(self.side, self.q, self.a)

    def heading_bin(self, theta: np.ndarray) -> np.ndarray:
        """Nearest of the ``angles`` tabulated headings per quarter turn, ``(n,)`` int64."""
        ang = np.mod(np.asarray(theta, dtype=np.float64), 0.5 * math.pi) * (self.a / (0.5 * math.pi))
        return np.rint(ang).astype(np.int64) % self.a

    def lookup(self, pixels: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``alpha (n, P, P)`` and the patch origin ``row0, col0 (n,)`` for centres ``pixels (n, 2)``."""
        q = self.q
        u, v = pixels[:, 0], pixels[:, 1]
        iu, iv = np.floor(u), np.floor(v)
        fu, fv = (u - iu) * q, (v - iv) * q
        qu, qv = np.minimum(fu.astype(np.int64), q - 1), np.minimum(fv.astype(np.int64), q - 1)
        wu = (fu - qu).astype(np.float32)[:, None, None]
        wv = (fv - qv).astype(np.float32)[:, None, None]
        ai = self.heading_bin(theta)
        base = (qu * (q + 1) + qv) * self.a + ai
        t = self.table
        du, dv = (q + 1) * self.a, self.a
        alpha = (t[base] * (1 - wv) + t[base + dv] * wv) * (1 - wu) + (t[base + du] * (1 - wv) + t[base + du + dv] * wv) * wu
        return alpha, iv.astype(np.int64) + self.k_min, iu.astype(np.int64) + self.k_min


def smeared_coverage(cov: SquareCoverage, pixels: np.ndarray, theta: np.ndarray, length: np.ndarray,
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
        a, r0, c0 = cov.lookup(pixels + (t * length)[:, None] * d, theta)
        idx = (base + (r0 - row0) * big + (c0 - col0))[:, None] + grid[None, :]
        out[idx] += a.reshape(n, -1)  # one tap: no index repeats
    out = out.reshape(n, big, big)
    out *= 1.0 / len(ts)
    return out, row0, col0


def white_balance(images: np.ndarray, gains: np.ndarray, lo: int = 0, hi: int = 255) -> None:
    """Per-image, per-channel gains ``x <- clip(round(g_c x), lo, hi)`` in place (one lookup table per image).

    The gain is rounded to float32 and the product ``f32(x) g`` rounded half to even, as
    the per-image lookup table this replaced (``cv2.LUT``) did; one compiled pass over the
    block (the white-balance stage of :func:`percopt_cli.imaging.fx_kernels.photometric`).

    Parameters
    ----------
    images : (n, H, W, 3) uint8, C-contiguous; gains : (n, 3) exposure x white-balance gains.
    """
    photometric(images, {"white_balance": {"gains": np.ascontiguousarray(gains, dtype=np.float32),
                                           "wb_lo": np.float32(lo), "wb_hi": np.float32(hi)}})


def apply_shadows(images: np.ndarray, masks: np.ndarray, lo: int = 0) -> None:
    """Darken images in place by multiplicative masks: ``x <- max(round(x m / 255), lo)``.

    ``round(x m / 255)`` is OpenCV's ``multiply(scale=1/255)`` on uint8 (``x m`` is exact in
    float32 and never a half away from a multiple of 255; the shadows stage of
    :func:`percopt_cli.imaging.fx_kernels.photometric`).

    Parameters
    ----------
    images : (n, H, W, 3) uint8, C-contiguous; masks : (n, H, W, 3) uint8, 255 meaning no shade.
    """
    n = images.shape[0]
    if n == 0:
        return
    m = np.ascontiguousarray(masks, dtype=np.uint8).reshape(n, -1)
    photometric(images, {"shadows": {"masks": m, "sh_k": np.arange(n, dtype=np.int64), "sh_identity": -1,
                                     "sh_lo": np.float32(lo)}})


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

    ``sigma`` is tabulated per grey level in 1/16 grey levels, so ``|sigma z| = (16
    sigma)(16 |z|) / 256``; then ``x <- (x + round(sigma zpos)) - round(sigma zneg)`` with
    saturating uint8 arithmetic and rounding half to even (only one of the two parts is
    non-zero per sample, so this is exactly ``clip(x + round(sigma z), 0, 255)``): one
    compiled pass (:func:`percopt_cli.imaging.fx_kernels.sensor_noise`), the same bytes as the five
    OpenCV uint8 passes it replaced.
    """
    n = images.shape[0]
    if n == 0:
        return
    nb = images[0].size
    pos = np.ascontiguousarray(zpos, dtype=np.uint8).reshape(-1)
    neg = np.ascontiguousarray(zneg, dtype=np.uint8).reshape(-1)
    _noise_kernel(read, shot)(_c_flat(images), pos, neg, np.arange(n, dtype=np.int64) * nb)


def _noise_kernel(read: float, shot: float):
    """The compiled sensor-noise pass for ``(read, shot)``: ``f(images (n, B), pos, neg, offset)``.

    ``16 sigma(x)``, rounded and clipped to [0, 255], is a table over the 256 grey levels
    (float64, as before the kernels). The kernel computes it per sample in float32
    (``rint(sqrt(256 read^2 + 256 shot x))``, vectorized), which is used only where it
    equals the table at every grey level (checked here, in numpy's float32: the same IEEE
    operations); otherwise the table itself is read per sample (slower, the same bytes).
    """
    k = _kernels()
    fast = _noise_fast(read, shot)
    if fast is not None:
        return lambda images, pos, neg, off: k.sensor_noise(images, pos, neg, off, *fast)
    lut = _sigma_table(read, shot)
    return lambda images, pos, neg, off: k.sensor_noise_lut(images, pos, neg, off, lut)


def _sigma_table(read: float, shot: float) -> np.ndarray:
    """``16 sigma(x)`` per grey level, rounded and clipped to [0, 255] (float64 arithmetic), ``(256,)`` float32."""
    sigma = np.sqrt(read * read + shot * np.arange(256, dtype=np.float64))
    return np.clip(np.rint(16.0 * sigma), 0, 255).astype(np.float32)


def _noise_fast(read: float, shot: float) -> tuple[np.float32, np.float32] | None:
    """``(256 read^2, 256 shot)`` in float32 if ``min(rint(sqrt(a2 + b x)), 255)`` is the table at every x, else None."""
    a2, b = np.float32(256.0 * read * read), np.float32(256.0 * shot)
    fast = np.minimum(np.rint(np.sqrt(a2 + b * np.arange(256, dtype=np.float32))), np.float32(255.0))
    return (a2, b) if np.array_equal(fast, _sigma_table(read, shot)) else None


def jpeg(images: np.ndarray, quality: int) -> np.ndarray:
    """JPEG-compress and decompress each image (baseline, 4:2:0, IJG ``quality``), ``(n, H, W, 3)`` uint8.

    The images are encoded as one tall mosaic, each followed by a 16-row grey gap: every
    16 x 16 MCU lies inside one image or one gap when ``H`` and ``W`` are multiples of 16
    (others are padded by edge replication and cropped), and the decoder's chroma
    upsampling, which reads the neighbouring chroma rows, sees the constant gap rather
    than the next image. So the result does not depend on the other images of the batch
    (tested), at a fraction of the per-image call cost. RGB in, RGB out.
    """
    import cv2

    n, h, w, _ = images.shape
    ph, pw = -h % 16, -w % 16
    hh, ww = h + ph + 16, w + pw
    # rows: [gap 16][image 0 + pad][gap 16][image 1 + pad][gap 16]...: the gap is each slot's tail
    flat = np.full((16 + n * hh, ww, 3), 128, np.uint8)
    slots = flat[16:].reshape(n, hh, ww, 3)
    src = images if images.flags.c_contiguous else np.ascontiguousarray(images)
    slots[:, :h, :w] = cv2.cvtColor(src.reshape(n * h, w, 3), cv2.COLOR_RGB2BGR).reshape(n, h, w, 3)
    if ph:
        slots[:, h:h + ph, :w] = slots[:, h - 1:h, :w]
    if pw:
        slots[:, : h + ph, w:] = slots[:, : h + ph, w - 1:w]
    ok, buf = cv2.imencode(".jpg", flat, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - OpenCV built without JPEG
        raise RuntimeError("OpenCV could not encode JPEG")
    # decode straight to RGB; no EXIF orientation pass (the buffer has none): the same bytes, cheaper
    flags = getattr(cv2, "IMREAD_COLOR_RGB", None)
    if flags is None:  # pragma: no cover - OpenCV < 4.10
        dec = cv2.imdecode(buf, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)[..., ::-1]
    else:
        dec = cv2.imdecode(buf, flags | cv2.IMREAD_IGNORE_ORIENTATION)
    return np.ascontiguousarray(dec[16:].reshape(n, hh, ww, 3)[:, :h, :w])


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


# --------------------------------------------------------------------------- effects


class _Fx:
    """Base of this module's effects (the Effect interface of render.py, duck-typed).

    ``draws`` uniforms per image, ``apply(frame)`` in place; ``randomizes`` effects are
    skipped for clean images (``render(states, rng=None)``).
    """

    name: ClassVar[str] = ""
    draws: int = 0
    randomizes: bool = True

    def __init__(self, r, cfg) -> None:
        self.r = r
        params = getattr(r, "effect_params", None) or {}
        self.p = params.get(self.name) or dict(DEFAULTS.get(self.name, {}))

    def apply(self, frame) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def _lohi(self) -> tuple[int, int]:
        m = int(getattr(self.r, "margin", 0))
        return m, 255 - m


RED_CAR = np.array([[205, 28, 32], [225, 40, 36], [185, 22, 30]], np.float64)
ROOF = np.array([[190, 62, 46], [205, 40, 36], [165, 48, 40]], np.float64)
DARK_CAR = np.array([42.0, 44.0, 50.0])
BRAKE = np.array([250.0, 24.0, 20.0])
CANOPY = np.array([38.0, 74.0, 34.0])
CONCRETE = np.array([168.0, 166.0, 160.0])
RAIL = np.array([70.0, 70.0, 74.0])
WHITE = np.array([244.0, 244.0, 240.0])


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


class Shadows(_Fx):
    """Long cast shadows of a low sun: one of 32 masks drawn once per scene, per shaded image.

    Each mask holds the shadows of eight to fourteen casters (trees and buildings, many
    outside the view) swept along one sun azimuth by about ``length_px``; the soft edge is
    a penumbra of about a pixel. Inside a shadow the image is darkened by ``strength``.
    """

    name = "shadows"
    draws = 2
    BANK = 32
    photo_slot = "shadows"

    def __init__(self, r, cfg) -> None:
        super().__init__(r, cfg)
        import cv2

        size = r.camera.size
        rng = np.random.default_rng(np.random.SeedSequence([r.config.texture_seed, 31]))
        ss = 2
        o = (np.arange(ss) + 0.5) / ss - 0.5
        g = (np.arange(size)[:, None] + o[None, :]).ravel()
        uu, vv = np.meshgrid(g, g)
        masks = np.full((self.BANK + 1, size, size, 3), 255, np.uint8)  # the last: no shade
        length = float(self.p["length_px"])
        for b in range(self.BANK):
            az = rng.uniform(0, 2 * math.pi)
            d = np.array([math.cos(az), math.sin(az)])
            shade = np.zeros(uu.shape, bool)
            for _ in range(int(rng.integers(8, 15))):
                c0 = rng.uniform(-0.2 * size, 1.2 * size, 2)
                rad = rng.uniform(0.03, 0.09) * size
                ln = length * rng.uniform(0.6, 1.4)
                # only the samples of the caster's bounding box (one pixel of margin): outside it
                # every distance exceeds rad, and inside it the formula is the same, so the bits are
                u0, u1 = np.searchsorted(g, [min(c0[0], c0[0] + ln * d[0]) - rad - 1, max(c0[0], c0[0] + ln * d[0]) + rad + 1])
                v0, v1 = np.searchsorted(g, [min(c0[1], c0[1] + ln * d[1]) - rad - 1, max(c0[1], c0[1] + ln * d[1]) + rad + 1])
                rel_u, rel_v = uu[v0:v1, u0:u1] - c0[0], vv[v0:v1, u0:u1] - c0[1]
                t = np.clip(rel_u * d[0] + rel_v * d[1], 0.0, ln)
                dist = np.hypot(rel_u - t * d[0], rel_v - t * d[1])
                shade[v0:v1, u0:u1] |= dist <= rad
            cov = shade.reshape(size, ss, size, ss).mean(axis=(1, 3)).astype(np.float32)
            cov = cv2.GaussianBlur(cov, (0, 0), 0.6)
            masks[b] = np.rint(255.0 * (1.0 - float(self.p["strength"]) * cov)).astype(np.uint8)[..., None]
        self.masks = masks
        self._flat_masks = masks.reshape(self.BANK + 1, -1)
        _kernels()  # numba and the kernels loaded with the renderer, not at the first image

    def prepare(self, frame) -> dict[str, Any]:
        """The shadows stage's arguments of :func:`photometric`: which mask each image takes."""
        u = frame.draws[self.name]
        k = np.minimum((u[:, 1] * self.BANK).astype(np.int64), self.BANK - 1)
        k[u[:, 0] >= self.p["probability"]] = self.BANK  # the identity mask: x * 255 / 255 = x exactly
        return {"masks": self._flat_masks, "sh_k": k, "sh_identity": self.BANK, "sh_lo": np.float32(self._lohi()[0])}

    def apply(self, frame) -> None:
        draw_photometric(frame, [self])


class WhiteBalance(_Fx):
    """Exposure (+-``exposure`` stops) and red/blue gains (+-``balance``) per image."""

    name = "white_balance"
    draws = 3
    photo_slot = "white_balance"

    def __init__(self, r, cfg) -> None:
        super().__init__(r, cfg)
        _kernels()  # numba and the kernels loaded with the renderer, not at the first image

    def prepare(self, frame) -> dict[str, Any]:
        """The white-balance stage's arguments of :func:`photometric`: per-image channel gains (float32)."""
        u = frame.draws[self.name]
        e = 2.0 ** (self.p["exposure"] * (2 * u[:, 0] - 1))
        b = self.p["balance"]
        gains = np.stack([e * (1 + b * (2 * u[:, 1] - 1)), e, e * (1 + b * (2 * u[:, 2] - 1))], axis=-1)
        lo, hi = self._lohi()
        return {"gains": gains.astype(np.float32), "wb_lo": np.float32(lo), "wb_hi": np.float32(hi)}

    def apply(self, frame) -> None:
        draw_photometric(frame, [self])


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


class SensorNoise(_Fx):
    """Poisson-Gaussian sensor noise (``read``, ``shot``) from a bank of normals at a random offset per image.

    The noise saturates at 0 and 255 (as a sensor does), unlike the paper's noise."""

    name = "sensor_noise"
    draws = 1
    photo_slot = "sensor_noise"

    def __init__(self, r, cfg) -> None:
        super().__init__(r, cfg)
        rng = np.random.default_rng(np.random.SeedSequence([r.config.texture_seed, 41]))
        self.nbytes = int(np.prod(r.image_shape))
        size = max(1 << 21, 4 * self.nbytes)
        z16 = np.rint(16.0 * np.clip(rng.standard_normal(size), -4, 4)).astype(np.int16)
        # the bank split into its positive and negative parts (the numpy reference's form, tests/fx_reference.py)
        self.pos = np.maximum(z16, 0).astype(np.uint8)
        self.neg = np.maximum(-z16, 0).astype(np.uint8)
        self.win_pos = np.lib.stride_tricks.sliding_window_view(self.pos, self.nbytes)
        self.win_neg = np.lib.stride_tricks.sliding_window_view(self.neg, self.nbytes)
        self.span = size - self.nbytes + 1
        self.z8 = z16.astype(np.int8)  # |16 z| <= 64: the bank as one signed stream for the kernel
        read, shot = float(self.p["read"]), float(self.p["shot"])
        _kernels()  # numba and the kernels loaded with the renderer, not at the first image
        fast = _noise_fast(read, shot)
        # the float32 sigma formula where it is the float64 table at every grey level, else the table
        self._sigma = {"sn_a2": fast[0] if fast else np.float32(0), "sn_b": fast[1] if fast else np.float32(0),
                       "sn_lut": _sigma_table(read, shot), "sn_table": fast is None}

    def prepare(self, frame) -> dict[str, Any]:
        """The sensor-noise stage's arguments of :func:`photometric`: each image's window of the bank."""
        off = (frame.draws[self.name][:, 0] * self.span).astype(np.int64)
        return {"z8": self.z8, "sn_off": off, **self._sigma}

    def apply(self, frame) -> None:
        draw_photometric(frame, [self])


class Jpeg(_Fx):
    """JPEG compression artefacts at ``quality``: :func:`percopt_cli.imaging.jpeg.jpeg_roundtrip` (OpenCV per image)."""

    name = "jpeg"

    def apply(self, frame) -> None:
        from percopt_cli.imaging.jpeg import jpeg_roundtrip

        images = frame.images
        if images.flags.c_contiguous:
            jpeg_roundtrip(images, int(self.p["quality"]), out=images)
        else:
            images[...] = jpeg_roundtrip(images, int(self.p["quality"]))


EFFECTS: dict[str, type] = {
    "red_objects": RedObjects,
    "marked_vehicle": MarkedVehicle,
    "occlusion": Occlusion,
    "shadows": Shadows,
    "tilt": Tilt,
    "white_balance": WhiteBalance,
    "sensor_noise": SensorNoise,
    "jpeg": Jpeg,
}
"""This module's effects by pipeline name (render.py merges them into its registry)."""

"""q(x): the camera images of states, batched, with seeded randomization.

The paper's measurement is ``zeta_k = q(x(k tau))``: a top-down RGB image of the scene
with a red square vehicle at the position ``(a, b)`` rotated by the heading ``theta``.
:class:`Renderer` draws the static background once per scene and then composites, for a
batch of states ``(N, 3)``, the vehicle and the per-image randomization.

How each image is drawn. The effects below are *fused*: for a block of images each one
computes its per-image parameters with vectorized numpy (``prepare``), and one compiled
call (:func:`percopt_cli.imaging.kernels.draw_fused`) then builds every image in a small scratch
buffer that stays in the core's cache -- background, distractors, vehicle, noise -- and
writes it to the output once. The effects
that are not fused (blur, and the realistic effects of :mod:`percopt_cli.imaging.effects`) run on
the whole block between fused runs, in the preset's order; a run of consecutive per-pixel
photometric effects (shadows, white balance, this noise, sensor noise) is one compiled
pass too (:func:`percopt_cli.imaging.effects.draw_photometric`), each image read and written once.

1. *background* -- a copy of one of ``LEVELS**2`` pre-jittered backgrounds (brightness
   offset x contrast gain drawn per image, quantized to ``LEVELS`` values each);
2. *distractors* -- up to ``render.randomize.distractors`` non-red blobs at random places;
3. *vehicle* -- the red square, coverage ``alpha = 1_S * T`` (the square convolved with the
   tent filter ``T(x, y) = tri(x) tri(y)`` of half-width one pixel, sampled at pixel
   centres).  The tent's spectrum has double zeros at every non-zero integer frequency,
   so the sampled coverage has exactly the square's area and centroid, whatever the
   sub-pixel position: the red centroid moves with the vehicle.  The coverage comes from
   a table over sub-pixel offsets (bilinear) and headings (nearest of ``ANGLE_BINS``
   per quarter turn; the square repeats every quarter turn);
4. *blur* -- an optional Gaussian blur (optics);
5. *noise* -- additive sensor noise from a precomputed bank of Gaussian samples at a
   random offset per image.  The backgrounds and colours are limited to
   ``[m, 255 - m]`` with ``m`` the largest noise value, so the addition never saturates
   and runs in plain ``uint8`` arithmetic.

Randomness: ``render(states, rng)`` draws one row of uniforms per image,
``rng.random((N, K))``, and every random choice of an image is a function of its row.
Rendering a batch is therefore the same as rendering its pieces in order with the same
generator, and the same generator state always gives the same bytes.  ``rng=None``
draws clean images: background at unit gain, the vehicle, nothing else.

Effects are entries of :data:`EFFECTS` (a registry) applied in the order a difficulty
preset lists (:data:`PRESETS`); adding an effect is adding one class and one name. The
paper's effects are in :mod:`percopt_cli.imaging.paper`, the others in
:mod:`percopt_cli.imaging.effects`; :mod:`percopt_cli.imaging.frame` holds the frame, the
effect interface and how runs of effects are drawn.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from percopt_cli.core.config import DiscObstacle, EnclosureObstacle, ExperimentConfig, RandomizeConfig, RenderConfig
from percopt_cli.core.errors import ConfigError
from percopt_cli.imaging import effects as _fx
from percopt_cli.imaging.effects import resolve as resolve_effects
from percopt_cli.imaging.frame import Effect, Frame, _draw_run, _runs
from percopt_cli.imaging.paper import (
    ANGLE_BINS,
    ASPHALT,
    BASE_REDNESS,
    BLOCK_BYTES,
    GRASS,
    ISLAND,
    KERB,
    LEVELS,
    MARK,
    OFFSET_BINS,
    PARKED,
    Background,
    Blur,
    Distractors,
    Noise,
    Vehicle,
    _noise_margin,
    _smooth_noise,
)
from percopt_cli.world.camera import Camera
from percopt_cli.world.scene import Scene

__all__ = ["Renderer", "Frame", "Effect", "EFFECTS", "PRESETS", "redness", "redness_centroid"]


def redness(images: np.ndarray, vehicle_color: tuple[int, int, int] = (220, 30, 30)) -> np.ndarray:
    """Vehicle coverage estimated from colour, ``(N, H, W)`` float32, 0 on the scene, 1 on the vehicle.

    ``(R - (G + B)/2 - BASE_REDNESS) / (redness of the vehicle - BASE_REDNESS)``: every scene
    colour has the same redness, so this is linear in the vehicle's coverage.
    """
    img = np.asarray(images, dtype=np.float32)
    vc = np.asarray(vehicle_color, dtype=np.float32)
    scale = float(vc[0] - 0.5 * (vc[1] + vc[2]) - BASE_REDNESS)
    return (img[..., 0] - 0.5 * (img[..., 1] + img[..., 2]) - BASE_REDNESS) / scale


def redness_centroid(
    images: np.ndarray, threshold: float = 0.1, vehicle_color: tuple[int, int, int] = (220, 30, 30)
) -> np.ndarray:
    """Centroid ``(N, 2)`` (u, v), pixels, of the red part of each image (NaN where none).

    Pixels weigh their :func:`redness` clipped to [0, 1], and zero below ``threshold``
    (which removes sensor noise); only the vehicle is red.
    """
    w = np.clip(redness(images, vehicle_color), 0.0, 1.0)
    w[w < threshold] = 0.0
    total = w.sum(axis=(1, 2))
    h, wd = w.shape[1:3]
    vv, uu = np.mgrid[0:h, 0:wd].astype(np.float32)
    with np.errstate(invalid="ignore", divide="ignore"):
        cu = (w * uu).sum(axis=(1, 2)) / total
        cv = (w * vv).sum(axis=(1, 2)) / total
    return np.stack([cu, cv], axis=-1).astype(np.float64)


EFFECTS: dict[str, type[Effect]] = {
    "background": Background,
    "distractors": Distractors,
    "vehicle": Vehicle,
    "blur": Blur,
    "noise": Noise,
}

PRESETS: dict[str, tuple[str, ...]] = {
    "paper": ("background", "distractors", "vehicle", "blur", "noise"),
}
EFFECTS.update(_fx.EFFECTS)  # the realistic / hard effects (effects.py)
PRESETS.update({name: resolve_effects(name).names for name in _fx.PRESETS if name != "paper"})


def _enabled(name: str, cfg: RandomizeConfig) -> bool:
    """Whether the randomization config switches the effect on (0 switches it off)."""
    return {
        "distractors": cfg.distractors > 0,
        "blur": cfg.blur > 0,
        "noise": cfg.noise > 0,
    }.get(name, True)


# --------------------------------------------------------------------------- the renderer


class Renderer:
    """q(x): draws camera images of states ``(a, b, theta)``.

    Build one with :meth:`from_config`; :attr:`background` is drawn once per scene.
    """

    def __init__(self, scene: Scene, camera: Camera, config: RenderConfig) -> None:
        self.scene = scene
        self.camera = camera
        self.config = config
        rand = config.randomize
        # render.difficulty + render.effects -> the pipeline (effects.py); 'paper' is PRESETS['paper'].
        resolved = resolve_effects(config.difficulty, config.effects)
        self.effect_params = resolved.params
        self.vehicle_stage = resolved.vehicle  # 'vehicle' or 'marked_vehicle': the stage that draws it
        names = [nm for nm in resolved.names if _enabled(nm, rand)]
        self.effect_names = tuple(names)
        size = camera.size
        self.image_shape = (size, size, 3)
        self.image_bytes = size * size * 3
        self.margin = _noise_margin(rand.noise) if "noise" in names else 0
        if self.margin > 100:
            raise ConfigError(f"render.randomize.noise: {rand.noise} is too strong for 8-bit images; use <= 28")
        self.side_px = config.vehicle_size / camera.metres_per_pixel
        if self.side_px > size:
            raise ConfigError(
                f"render.vehicle_size: {config.vehicle_size} m is {self.side_px:.1f} px, larger than the "
                f"{size}-px image; lower it or enlarge camera.extent"
            )
        self.vehicle_reach = self.side_px / math.sqrt(2.0) + 1.0  # coverage support radius, px
        self.background = self._draw_background()
        self._build_vehicle_table()
        self.effects: list[Effect] = [EFFECTS[nm](self, rand) for nm in names]
        self.n_draws = sum(e.draws for e in self.effects)
        self.block = max(1, BLOCK_BYTES // self.image_bytes)

    @classmethod
    def from_config(cls, cfg: ExperimentConfig) -> "Renderer":
        """The renderer of an experiment (scene, camera and render sections)."""
        return cls(Scene.from_config(cfg.scene), Camera.from_config(cfg.camera), cfg.render)

    # ----------------------------------------------------------------- background

    def _draw_background(self) -> np.ndarray:
        """Grass, asphalt ring and roads, lane mark, island kerb, parked obstacles (drawn once)."""
        cam, scene = self.camera, self.scene
        size = cam.size
        rng = np.random.default_rng(np.random.SeedSequence([self.config.texture_seed, 0]))
        ss = 4
        offs = (np.arange(ss) + 0.5) / ss - 0.5
        fine = (np.arange(size, dtype=np.float64)[:, None] + offs[None, :]).ravel()
        uu, vv = np.meshgrid(fine, fine)
        pts = cam.pixel_to_world(np.stack([uu.ravel(), vv.ravel()], axis=-1))

        def coverage(mask: np.ndarray) -> np.ndarray:
            return mask.reshape(size, ss, size, ss).mean(axis=(1, 3))[..., None]

        mpp = cam.metres_per_pixel
        grain = _smooth_noise(rng, size, scale=max(1.0, 0.06 / mpp))[..., None]
        fine_grain = rng.standard_normal((size, size, 1))
        img = GRASS + 9.0 * grain + 3.0 * fine_grain
        ring = scene.config.roundabout
        if ring is not None:
            rr = np.linalg.norm(pts - np.asarray(ring.center), axis=1)
            isl = coverage(rr < ring.island_radius)
            img = img + isl * (ISLAND - GRASS)
        road = scene.road_coverage(cam, supersample=ss)[..., None]
        asphalt = ASPHALT + 2.5 * fine_grain
        img = img + road * (asphalt - img)
        if ring is not None:
            kerb_w = max(0.012, 0.8 * mpp)
            kerb = coverage(np.abs(rr - ring.island_radius) < kerb_w / 2)
            img = img + kerb * (KERB - img)
            if ring.lane_mark:
                mid = 0.5 * (ring.island_radius + ring.outer_radius)
                phi = np.arctan2(pts[:, 1] - ring.center[1], pts[:, 0] - ring.center[0])
                dashes = max(8, int(round(2 * math.pi * mid / 0.06)))
                on = (np.abs(rr - mid) < max(0.006, 0.35 * mpp)) & (np.sin(dashes * phi) > 0)
                img = img + coverage(on) * (MARK - img)
        for obs in scene.config.obstacles:
            if isinstance(obs, EnclosureObstacle) or any(v != 0 for v in obs.velocity):
                continue  # curbs are not drawn; moving obstacles are not part of the static background
            if isinstance(obs, DiscObstacle) and ring is not None:
                cd = math.hypot(obs.center[0] - ring.center[0], obs.center[1] - ring.center[1])
                if cd + obs.radius <= ring.island_radius + 1e-9:
                    continue  # the island is drawn as such
            single = Scene.from_config(scene.config.model_copy(update={"obstacles": [obs], "roads": []}))
            inside = single.obstacle_clearance(pts)[:, 0] < 0
            img = img + coverage(inside) * (PARKED - img)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    # ----------------------------------------------------------------- vehicle

    def _build_vehicle_table(self) -> None:
        """Tent-filtered coverage of the square for OFFSET_BINS^2 sub-pixel offsets x ANGLE_BINS headings.

        Each map is the splat (bilinear weights = tent filter) of an M x M grid of point
        masses filling the square: its sum is the square's area and its centroid the
        square's centre, exactly (:func:`percopt_cli.imaging.effects.coverage_table`, built
        once per process and size; rows of ``P * P``).
        """
        table, self.k_min, self.patch = _fx.coverage_table(float(self.side_px), OFFSET_BINS, ANGLE_BINS)
        self._table = table.reshape(table.shape[0], -1)

    def _coverage_lookup(self, pixels: np.ndarray, theta: np.ndarray):
        """Table rows and bilinear weights of the coverage of each vehicle, and its patch's top-left pixel.

        Returns ``base (n,)`` (row of the table at the lower sub-pixel bins), ``wu, wv (n,)``
        float32 (weights of the upper bins), ``row0, col0 (n,)`` and the row steps ``du, dv``
        of the next ``u`` and ``v`` bins.
        """
        q = OFFSET_BINS
        u, v = pixels[:, 0], pixels[:, 1]
        iu, iv = np.floor(u), np.floor(v)
        fu, fv = (u - iu) * q, (v - iv) * q
        qu, qv = np.minimum(fu.astype(np.int64), q - 1), np.minimum(fv.astype(np.int64), q - 1)
        wu, wv = (fu - qu).astype(np.float32), (fv - qv).astype(np.float32)
        ang = np.mod(np.asarray(theta, dtype=np.float64), 0.5 * math.pi) * (ANGLE_BINS / (0.5 * math.pi))
        ai = np.rint(ang).astype(np.int64) % ANGLE_BINS
        base = (qu * (q + 1) + qv) * ANGLE_BINS + ai
        return base, wu, wv, iv.astype(np.int64) + self.k_min, iu.astype(np.int64) + self.k_min, (q + 1) * ANGLE_BINS, ANGLE_BINS

    def vehicle_coverage(self, pixels: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Coverage ``alpha (n, P, P)`` and the patch's pixel ``rows (n, P)``, ``cols (n, P)``.

        ``alpha = (1_S * T)`` sampled at the patch's pixel centres, for the square ``S``
        of side ``side_px`` centred at ``pixels`` and rotated by ``theta``; bilinear in the
        sub-pixel offset, nearest of ANGLE_BINS in ``theta mod pi/2``. (The renderer draws
        the same coverage in :func:`percopt_cli.imaging.kernels.blend_coverage`.)
        """
        p = self.patch
        base, wu, wv, row0, col0, du, dv = self._coverage_lookup(pixels, theta)
        wu, wv = wu[:, None], wv[:, None]
        t = self._table
        alpha = (t[base] * (1 - wv) + t[base + dv] * wv) * (1 - wu) + (t[base + du] * (1 - wv) + t[base + du + dv] * wv) * wu
        k = np.arange(p)
        return alpha.reshape(-1, p, p), row0[:, None] + k[None, :], col0[:, None] + k[None, :]

    # ----------------------------------------------------------------- rendering

    def render(self, states: np.ndarray, rng: np.random.Generator | None = None, out: np.ndarray | None = None,
               *, omit: frozenset[str] = frozenset()) -> np.ndarray:
        """Images ``zeta = q(x)`` of a batch of states.

        Parameters
        ----------
        states : (N, 3) float, ``(a, b, theta)`` in metres and radians (a (3,) state is one image).
        rng : the generator of the randomization; None draws clean images. Consumes exactly
            ``rng.random((N, n_draws))``.
        out : optional (N, H, W, 3) uint8 C-contiguous array to draw into.
        omit : names of effects not to draw (their draws are still consumed, so everything else
            is the same): ``{self.vehicle_stage}`` gives an image's twin without the vehicle
            (:mod:`percopt_cli.imaging.visibility`).

        Returns
        -------
        (N, H, W, 3) uint8 images (``out`` when given).
        """
        x = np.asarray(states, dtype=np.float64)
        if x.ndim == 1:
            x = x[None]
        if x.ndim != 2 or x.shape[1] != 3:
            raise ValueError(f"states must be (N, 3) (a, b, theta); got shape {x.shape}")
        n = x.shape[0]
        shape = (n,) + self.image_shape
        if out is None:
            out = np.empty(shape, np.uint8)
        elif out.shape != shape or out.dtype != np.uint8 or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous uint8 array of shape {shape}")
        pixels = self.camera.world_to_pixel(x[:, :2])
        theta = x[:, 2]
        for s in range(0, n, self.block):
            e = min(n, s + self.block)
            draws = None
            if rng is not None:
                draws = self.split_draws(rng.random((e - s, self.n_draws)))
            frame = Frame(images=out[s:e], pixels=pixels[s:e], theta=theta[s:e], draws=draws)
            effects = [eff for eff in self.effects if not (eff.randomizes and frame.clean) and eff.name not in omit]
            for kind, run in _runs(effects):
                _draw_run(frame, kind, run)
        return out

    def split_draws(self, u: np.ndarray) -> dict[str, np.ndarray]:
        """Each effect's columns of a block's uniforms ``u (n, n_draws)``, by effect name (views)."""
        draws, c = {}, 0
        for eff in self.effects:
            draws[eff.name] = u[:, c:c + eff.draws]
            c += eff.draws
        return draws

    def skip(self, rng: np.random.Generator, n: int) -> None:
        """Advance ``rng`` exactly as rendering ``n`` images would."""
        if n > 0 and self.n_draws:
            for s in range(0, n, self.block):
                rng.random((min(n, s + self.block) - s, self.n_draws))

    def vehicle_margin(self) -> float:
        """World distance, metres, from the vehicle centre to the edge of what it colours."""
        return self.vehicle_reach * self.camera.metres_per_pixel

    def describe(self) -> dict[str, Any]:
        """Plain description (for manifests and logs)."""
        return {
            "effects": list(self.effect_names),
            "levels": LEVELS,
            "offset_bins": OFFSET_BINS,
            "angle_bins": ANGLE_BINS,
            "noise_margin": self.margin,
            "vehicle_side_px": self.side_px,
        }

"""Harder images for q(x): the ``realistic`` and ``hard`` difficulty presets and their effects, one module each.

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

Each effect is a class in a module of its own (the table's name, ``marking`` and
``motion_blur`` in :mod:`.marked_vehicle`), listed by pipeline name in :data:`EFFECTS`, the
registry :mod:`percopt_cli.imaging.render` merges into its own (as scipy's ``METHODS`` lists
its solvers); adding an effect is adding a module, a :data:`~.presets.SPEC` entry and a line
of :data:`EFFECTS`. :mod:`.presets` holds the presets and :func:`resolve`,
:mod:`.photometric` the one-pass per-pixel stages, :mod:`.coverage` the vehicle's coverage
and :mod:`._common` what the effects share.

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

from percopt_cli.imaging.effects._common import stamp
from percopt_cli.imaging.effects.coverage import SquareCoverage, coverage_table, smeared_coverage
from percopt_cli.imaging.effects.jpeg import Jpeg, jpeg_roundtrip
from percopt_cli.imaging.effects.marked_vehicle import WHITE, MarkedVehicle
from percopt_cli.imaging.effects.occlusion import CANOPY, CONCRETE, RAIL, Occlusion
from percopt_cli.imaging.effects.photometric import PHOTO_SLOTS, draw_photometric, photo_slot, photometric
from percopt_cli.imaging.effects.presets import (
    DEFAULTS,
    ORDER,
    PAPER,
    PRESETS,
    SPEC,
    VEHICLE_SWITCHES,
    ResolvedEffects,
    resolve,
)
from percopt_cli.imaging.effects.red_objects import BRAKE, DARK_CAR, RED_CAR, ROOF, RedObjects
from percopt_cli.imaging.effects.sensor_noise import SensorNoise, sensor_noise, sensor_noise_split
from percopt_cli.imaging.effects.shadows import Shadows, apply_shadows
from percopt_cli.imaging.effects.tilt import Tilt, perspective_map, warp
from percopt_cli.imaging.effects.white_balance import WhiteBalance, white_balance

__all__ = [
    "ORDER", "PAPER", "DEFAULTS", "PRESETS", "SPEC", "VEHICLE_SWITCHES", "EFFECTS", "ResolvedEffects", "resolve",
    "stamp", "jpeg_roundtrip", "white_balance", "sensor_noise", "sensor_noise_split", "apply_shadows", "perspective_map",
    "warp", "photometric", "draw_photometric", "photo_slot", "PHOTO_SLOTS", "SquareCoverage", "coverage_table",
    "smeared_coverage", "RedObjects", "MarkedVehicle", "Occlusion", "Shadows", "Tilt", "WhiteBalance", "SensorNoise",
    "Jpeg", "RED_CAR", "ROOF", "DARK_CAR", "BRAKE", "CANOPY", "CONCRETE", "RAIL", "WHITE",
]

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
"""The effects by pipeline name, one module each (render.py merges them into its registry)."""

"""The fused photometric pass (shadows -> white_balance -> noise -> sensor_noise in one pass per image).

The renderer draws a run of consecutive photometric effects with one call of
``fx_kernels.photometric``; each effect alone is the same kernel with only its stage on.
These tests check that the fused run draws the bytes of the effects applied one after the
other (each effect's own ``apply``; render.py's paper noise by the paper kernel), and the
stages against independent formulas. (Each effect's ``apply`` is checked against the numpy
implementation it replaced in tests/test_effects.py.)

The pass is float32 arithmetic on integers in [0, 255]; the last tests check, on every
input the shadow and sensor-noise steps can take, that its float32 roundings are the exact
ones (the integer formulas are the independent reference).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from percopt_cli.core.config import load_config
from percopt_cli.imaging import effects as fx
from percopt_cli.imaging import render as R
from percopt_cli.imaging.effects.sensor_noise import _noise_fast, _sigma_table

PHOTO = ("shadows", "white_balance", "noise", "sensor_noise")


def _cfg(difficulty, effects=None, noise=None):
    from conftest import CONFIG

    cfg = load_config(CONFIG)
    cfg.render.difficulty = difficulty
    cfg.render.effects = dict(effects or {})
    if noise is not None:
        cfg.render.randomize.noise = noise
    return cfg


def _states(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-0.9, 0.9, (n, 2)), rng.uniform(-math.pi, math.pi, n)])


def _one_by_one(r: R.Renderer, states: np.ndarray, seed: int) -> np.ndarray:
    """The renderer's images with every effect applied alone, in order (its own ``apply``)."""
    n = states.shape[0]
    assert n <= r.block
    out = np.empty((n,) + r.image_shape, np.uint8)
    u = np.random.default_rng(seed).random((n, r.n_draws))
    draws = r.split_draws(u)
    frame = R.Frame(images=out, pixels=r.camera.world_to_pixel(states[:, :2]), theta=states[:, 2], draws=draws)
    for eff in r.effects:
        eff.apply(frame)
    return out


CASES = [
    ("realistic", {}, None),
    ("hard", {}, None),
    ("realistic", {"shadows": False}, None),
    ("realistic", {"white_balance": False}, None),  # the paper noise then wraps where shadows leave x > 255 - m
    ("hard", {"sensor_noise": False}, None),
    ("realistic", {}, 0.0),  # no paper noise: margin 0, the clip ranges are [0, 255]
    ("hard", {"shadows": False, "white_balance": False}, None),  # the run is [noise, sensor_noise]
    ("realistic", {"shadows": {"probability": 1.0, "strength": 0.9}, "white_balance": {"exposure": 1.0, "balance": 0.5},
                   "sensor_noise": {"read": 4.685413206095355, "shot": 1.6172707164631817}}, None),  # sigma table path
    ("paper", {"shadows": True, "sensor_noise": True}, None),  # paper + two effects: the run is [shadows, noise, sn]
    ("paper", {"sensor_noise": True}, None),  # noise in the paper kernel's run, sensor noise alone
]


@pytest.mark.parametrize(("difficulty", "effects", "noise"), CASES)
def test_the_fused_run_draws_the_bytes_of_the_effects_one_by_one(difficulty, effects, noise):
    r = R.Renderer.from_config(_cfg(difficulty, effects, noise))
    names = [e.name for e in r.effects]
    runs = [(kind, [e.name for e in run]) for kind, run in R._runs(r.effects)]
    paper = ("background", "distractors", "vehicle", "marked_vehicle", "blur")
    # the paper noise joins the paper kernel's run when it follows the paper effects, else the photometric run
    photo_names = [nm for i, nm in enumerate(names) if nm in PHOTO and not (nm == "noise" and names[i - 1] in paper)]
    photo_runs = [run for kind, run in runs if kind == "photo"]
    assert sum(photo_runs, []) == photo_names  # every photometric effect drawn in a photometric run, in order
    if len(photo_names) > 1:
        assert len(photo_runs) == 1  # one pass for all of them
    states = _states(300, seed=len(names))
    fused = r.render(states, np.random.default_rng(7))
    alone = _one_by_one(r, states, seed=7)
    diff = fused != alone
    assert not diff.any(), f"{difficulty} {effects}: {diff.sum()} bytes differ (runs {runs})"
    assert fused.std() > 0


def test_runs_keep_the_paper_pipeline_in_one_paper_kernel_call():
    r = R.Renderer.from_config(_cfg("paper"))
    assert [(k, [e.name for e in run]) for k, run in R._runs(r.effects)] == [
        ("fused", ["background", "distractors", "vehicle", "noise"])]
    r = R.Renderer.from_config(_cfg("realistic"))
    kinds = [(k, [e.name for e in run]) for k, run in R._runs(r.effects)]
    assert ("photo", list(PHOTO)) in kinds and kinds[-1] == ("apply", ["jpeg"])


def _stages(rng, n, nb):
    """Random arguments for every stage of ``fx_kernels.photometric`` on ``n`` images of ``nb`` bytes."""
    masks = rng.integers(0, 256, (9, nb), dtype=np.uint8)
    masks[8] = 255
    z16 = np.rint(16 * np.clip(rng.standard_normal(4 * nb), -4, 4)).astype(np.int16)
    bank = np.clip(np.rint(rng.standard_normal(4 * nb) * 3), -11, 11).astype(np.int8)
    return {
        "shadows": {"masks": masks, "sh_k": rng.integers(0, 9, n), "sh_identity": 8, "sh_lo": np.float32(11)},
        "white_balance": {"gains": rng.uniform(0.5, 1.8, (n, 3)).astype(np.float32),
                          "wb_lo": np.float32(11), "wb_hi": np.float32(244)},
        "noise": {"noise_bank": bank.view(np.uint8), "noise_off": rng.integers(0, 3 * nb, n)},
        "sensor_noise": {"z8": z16.astype(np.int8), "sn_off": rng.integers(0, 3 * nb, n), "z16": z16},
    }


def _sigma(read, shot):
    fast = _noise_fast(read, shot)
    return {"sn_a2": fast[0] if fast else np.float32(0), "sn_b": fast[1] if fast else np.float32(0),
            "sn_lut": _sigma_table(read, shot), "sn_table": fast is None}


@pytest.mark.parametrize(("read", "shot", "h", "w"), [
    (1.5, 0.15, 7, 9),  # 189 bytes per image: less than one chunk of 192
    (4.685413206095355, 1.6172707164631817, 11, 13),  # 429 bytes: two chunks and a part
    (32.0, 4.0, 16, 16),  # 768 bytes: four whole chunks
])
def test_each_stage_is_its_formula_and_the_pass_is_the_stages_in_turn(read, shot, h, w):
    rng = np.random.default_rng(3)
    n = 40
    x0 = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)  # the whole range: the noise wraps, the clips bite
    nb = h * w * 3
    st = _stages(rng, n, nb)
    z16 = st["sensor_noise"].pop("z16")
    st["sensor_noise"].update(_sigma(read, shot))
    flat = x0.reshape(n, nb)
    # independent formulas, stage by stage (float64 / integer numpy)
    sh = st["shadows"]
    m = sh["masks"][sh["sh_k"]].astype(np.int64)
    ref = np.maximum((flat * m * 2 + 255) // 510, 11)  # round(x m / 255): never a half
    ref = np.where((sh["sh_k"] == 8)[:, None], np.maximum(flat, 11), ref)
    g = np.tile(st["white_balance"]["gains"], (1, nb // 3))
    ref = np.clip(np.rint(ref.astype(np.float32) * g), 11, 244).astype(np.int64)
    nz = st["noise"]
    ref = (ref + np.stack([nz["noise_bank"][o:o + nb] for o in nz["noise_off"]])) % 256
    sn = st["sensor_noise"]
    zs = np.stack([z16[o:o + nb] for o in sn["sn_off"]])
    ref_u8 = ref.astype(np.uint8).reshape(x0.shape)
    ref_sn = ref_u8.copy()
    fx.sensor_noise_split(ref_sn, np.maximum(zs, 0).astype(np.uint8), np.maximum(-zs, 0).astype(np.uint8), read, shot)
    # the fused pass, all stages
    a = x0.copy()
    fx.photometric(a, st)
    assert np.array_equal(a, ref_sn)
    # the stages one call each equal the fused pass, for every subset of stages
    for mask in range(1, 16):
        use = [s for b, s in enumerate(fx.PHOTO_SLOTS) if mask >> b & 1]
        fused, seq = x0.copy(), x0.copy()
        fx.photometric(fused, {s: st[s] for s in use})
        for s in use:
            fx.photometric(seq, {s: st[s]})
        assert np.array_equal(fused, seq), use
    # the sensor-noise stage alone against the saturating two-part kernel
    b = ref_u8.copy()
    fx.photometric(b, {"sensor_noise": sn})
    assert np.array_equal(b, ref_sn)


# --------------------------------------------------------------------------- the float32 roundings, on every input
def test_the_float32_shadow_rounding_is_exact_for_every_pixel_and_mask_value():
    x, m = (a.ravel() for a in np.meshgrid(np.arange(256), np.arange(256)))
    f32 = np.rint(x.astype(np.float32) * m.astype(np.float32) * np.float32(1.0 / 255.0))  # photometric's
    assert np.array_equal(f32, (x * m + 127) // 255)  # round(x m / 255) in integers: x m / 255 is never a half
    assert np.array_equal(f32, np.rint(x * m / 255.0))


def test_the_float32_sensor_noise_rounding_is_half_to_even_for_every_sigma_and_noise_value():
    s, z = (a.ravel() for a in np.meshgrid(np.arange(256), np.arange(-128, 128)))
    p = s * z
    f32 = np.rint(s.astype(np.float32) * z.astype(np.float32) * np.float32(1.0 / 256.0))  # photometric's
    assert np.array_equal(f32, (p + 127 + ((p >> 8) & 1)) >> 8)  # p / 256 rounded half to even, in integers


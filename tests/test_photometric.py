"""The fused photometric pass (shadows -> white_balance -> noise -> sensor_noise in one pass per image).

The renderer draws a run of consecutive photometric effects with one call of
``fx_kernels.photometric``; each effect alone is the same kernel with only its stage on.
These tests check that the fused run draws the bytes of the effects applied one after the
other (each effect's own ``apply``; render.py's paper noise by the paper kernel), and the
stages against independent formulas. (Each effect's ``apply`` is checked against the numpy
implementation it replaced in tests/test_effects.py.)

Two kernels draw the pass: ``photometric`` (float32, any CPU) and ``photometric_vbmi``
(integer formulas and byte tables on 64-byte vectors, where the CPU has AVX-512 VBMI); the
tests run on both (the ``kernel`` fixture), and the integer formulas are checked against the
float32 ones on every input they can take.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from percopt_cli.core.config import load_config
from percopt_cli.imaging import effects as fx
from percopt_cli.imaging import fx_kernels as K
from percopt_cli.imaging import render as R

PHOTO = ("shadows", "white_balance", "noise", "sensor_noise")
VBMI = pytest.mark.skipif(not K.VBMI, reason="the byte-vector kernel needs AVX-512 VBMI")


@pytest.fixture(params=["vbmi", "float32"])
def kernel(request, monkeypatch):
    """Which kernel ``fx.photometric`` (and so every effect and the renderer) draws with."""
    if request.param == "vbmi" and not K.VBMI:
        pytest.skip("the byte-vector kernel needs AVX-512 VBMI")
    monkeypatch.setattr(K, "VBMI", request.param == "vbmi")
    return request.param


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
def test_the_fused_run_draws_the_bytes_of_the_effects_one_by_one(difficulty, effects, noise, kernel):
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
    fast = fx._noise_fast(read, shot)
    return {"sn_a2": fast[0] if fast else np.float32(0), "sn_b": fast[1] if fast else np.float32(0),
            "sn_lut": fx._sigma_table(read, shot), "sn_table": fast is None}


@pytest.mark.parametrize(("read", "shot", "h", "w"), [
    (1.5, 0.15, 7, 9),  # 189 bytes per image: less than one chunk of 192
    (4.685413206095355, 1.6172707164631817, 11, 13),  # 429 bytes: two chunks and a part
    (32.0, 4.0, 16, 16),  # 768 bytes: four whole chunks
])
def test_each_stage_is_its_formula_and_the_pass_is_the_stages_in_turn(read, shot, h, w, kernel):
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


# --------------------------------------------------------------------------- the integer formulas, on every input
def test_the_integer_shadow_formula_is_the_float32_one_for_every_pixel_and_mask_value():
    x, m = (a.ravel() for a in np.meshgrid(np.arange(256), np.arange(256)))
    f32 = np.rint(x.astype(np.float32) * m.astype(np.float32) * np.float32(1.0 / 255.0))  # photometric's
    assert np.array_equal(f32, (x * m + 127) // 255)  # photometric_vbmi's
    assert np.array_equal(f32, np.rint(x * m / 255.0))  # and x m / 255 rounded (never a half)


def test_the_integer_sensor_noise_rounding_is_float32_rint_for_every_sigma_and_noise_value():
    s, z = (a.ravel() for a in np.meshgrid(np.arange(256), np.arange(-128, 128)))
    p = s * z
    f32 = np.rint(s.astype(np.float32) * z.astype(np.float32) * np.float32(1.0 / 256.0))  # half to even
    assert np.array_equal(f32, (p + 127 + ((p >> 8) & 1)) >> 8)
    assert np.array_equal(p.astype(np.int16), p)  # the product is exact in a 16-bit word
    x = np.arange(256)[:, None]  # clip(x + r, 0, 255) as the signed saturating add of x - 128 and r, plus 128
    r = np.arange(-128, 128)[None, :]
    assert np.array_equal(np.clip(x - 128 + r, -128, 127) + 128, np.clip(x + r, 0, 255))


def _both(x, given):
    """``x`` drawn by the float32 kernel and by the byte-vector kernel (monkeypatch-free: the kernels directly)."""
    out = []
    for kern in (K.photometric, K.photometric_vbmi):
        args = []
        for slot, names in fx.PHOTO_SLOTS.items():
            prep = given.get(slot)
            args.append(prep is not None)
            args.extend(prep[k] if prep is not None else fx._PHOTO_ABSENT[k] for k in names)
        y = x.copy()
        kern(y.reshape(y.shape[0], -1), *args)
        out.append(y)
    return out


def _layouts(flat):
    """A byte stream as one image (vector steps and a tail) and as images of 189 bytes (the tail only)."""
    one = flat[None, :]
    k = -(-flat.size // 189)
    small = np.resize(flat, k * 189).reshape(k, 189)
    return one, small


@VBMI
@pytest.mark.parametrize("lo", [0, 11])
def test_the_vbmi_shadows_are_the_float32_ones_for_every_pixel_and_mask_value(lo):
    x, m = np.meshgrid(np.arange(256, dtype=np.uint8), np.arange(256, dtype=np.uint8))
    for xs, ms in zip(_layouts(x.ravel()), _layouts(m.ravel())):
        masks = np.concatenate([ms, np.full((1, ms.shape[1]), 255, np.uint8)])
        k = np.arange(xs.shape[0])
        k[::7] = masks.shape[0] - 1  # some images under the identity mask: only clipped
        st = {"shadows": {"masks": masks, "sh_k": k, "sh_identity": masks.shape[0] - 1, "sh_lo": np.float32(lo)}}
        a, b = _both(xs, st)
        assert np.array_equal(a, b)


@VBMI
@pytest.mark.parametrize(("lo", "hi"), [(0, 255), (11, 244)])
def test_the_vbmi_white_balance_is_the_float32_one_for_every_grey_level(lo, hi):
    rng = np.random.default_rng(5)
    # exact ties (t g a half for some t: rint to even) and random gains, each a table of 256 levels x 3 channels
    ties = np.array([[0.5, 1.5, 2.5], [1.0, 0.75, 1.25], [1.125, 0.625, 3.0], [0.0, 4.0, 0.25]], np.float32)
    gains = np.concatenate([ties, rng.uniform(0.3, 3.0, (60, 3)).astype(np.float32)])
    grey = np.repeat(np.arange(256, dtype=np.uint8), 3)  # pixel t has the level t in every channel
    x = np.tile(grey, (gains.shape[0], 1))
    st = {"white_balance": {"gains": gains, "wb_lo": np.float32(lo), "wb_hi": np.float32(hi)}}
    a, b = _both(x, st)
    assert np.array_equal(a, b)
    for xs in _layouts(grey)[1:]:  # the tail formula: images of 189 bytes, the channel of each byte kept
        g = np.repeat(gains[:1], xs.shape[0], axis=0)
        a, b = _both(xs, {"white_balance": {**st["white_balance"], "gains": g}})
        assert np.array_equal(a, b)


@VBMI
def test_the_vbmi_sensor_noise_is_the_float32_one_for_every_level_sigma_and_noise_value():
    x, z = np.meshgrid(np.arange(256, dtype=np.uint8), np.arange(-128, 128).astype(np.int8))
    z = z.ravel()
    for xs in _layouts(x.ravel()):
        nb = xs.shape[1]
        off = np.arange(xs.shape[0]) * nb  # image i reads z[i nb:(i + 1) nb]: the pairs of the layout
        bank = np.resize(z, xs.size + nb)
        for shift in range(256):  # every sigma at every level: the table rotated
            sig = ((np.arange(256) + shift) % 256).astype(np.float32)
            st = {"sensor_noise": {"z8": bank, "sn_off": off, "sn_a2": np.float32(0), "sn_b": np.float32(0),
                                   "sn_lut": sig, "sn_table": True}}
            a, b = _both(xs, st)
            assert np.array_equal(a, b), shift

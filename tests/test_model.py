"""perception/model.py: architectures, heads, presets, the model directory."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch

from percopt_cli.core.config import ModelConfig
from percopt_cli.core.errors import ConfigError, ModelError
from percopt_cli.perception.model import (
    FORMAT_VERSION,
    PRESETS,
    Architecture,
    _feature_centres,
    build_model,
    flops_per_image,
    load_model_dir,
    resolve_architecture,
    save_model_dir,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _meta():
    return {"camera": {"size": 32, "center": [0.0, 0.0], "extent": 2.0}, "normalization": {"mean": [0] * 3, "std": [1] * 3}}


@pytest.mark.parametrize(
    "stem,stride,depth",
    [("conv", 2, (1,)), ("conv", 1, (1, 1)), ("resnet", 4, (1,)), ("patch", 4, (1,)), ("patch", 2, (1, 1))],
)
def test_feature_centres_are_the_receptive_field_centres(stem, stride, depth):
    """The heatmap's location centres equal the centroid of each feature's input gradient.

    With all-ones convolution kernels (symmetric), identity batch norms and positive
    inputs, the gradient of one feature with respect to the input is symmetric about
    the centre of its receptive field; its centroid is that centre.
    """
    arch = Architecture(head="heatmap", width=4, depth=depth, stem=stem, stem_stride=stride, image_size=32)
    model = build_model(arch).eval()
    # Max pool routes the gradient of a tie to one corner; an average pool has the same
    # geometry (window and stride) and a symmetric gradient.
    for i, m in enumerate(model.body.stem):
        if isinstance(m, torch.nn.MaxPool2d):
            model.body.stem[i] = torch.nn.AvgPool2d(2)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.Conv2d):
                m.weight.fill_(1.0)
            if isinstance(m, torch.nn.BatchNorm2d):
                m.weight.fill_(1.0)
                m.bias.fill_(0.0)
    centres = _feature_centres(arch).numpy()
    n = arch.image_size // arch.stride
    x = torch.full((1, 3, 32, 32), 1.0, requires_grad=True)
    f = model.body(x)
    # An interior location: away from the zero padding, which breaks the symmetry.
    i = j = n // 2
    f[0, :, i, j].sum().backward()
    g = x.grad[0].abs().sum(0).numpy()
    vv, uu = np.mgrid[0:32, 0:32]
    centroid = np.array([(g * uu).sum() / g.sum(), (g * vv).sum() / g.sum()])
    np.testing.assert_allclose(centres[i * n + j], centroid, atol=1e-4)


@pytest.mark.parametrize("window", [0, 1, 2])
def test_heatmap_head_is_the_soft_argmax_with_offsets_over_its_window(window):
    arch = Architecture(head="heatmap", width=8, depth=(1,), stem="patch", stem_stride=4, image_size=32, window=window)
    head = build_model(arch, seed=3).head
    torch.manual_seed(window)
    with torch.no_grad():
        head.conv.weight.normal_()
        head.conv.bias.normal_()
    f = torch.randn(6, 8, 8, 8)
    res = head(f)
    # Independent computation in numpy: the softmax over the 8 x 8 map (window 0) or over the
    # Chebyshev ball of radius ``window`` around the arg-max cell (clipped at the map's edge),
    # renormalized there, weighting the located points c + 4 o.
    w = head.conv.weight.detach().numpy()[:, :, 0, 0]
    b = head.conv.bias.detach().numpy()
    out = np.einsum("oc,nchw->nohw", w, f.numpy().astype(np.float64)) + b[None, :, None, None]
    logits = out[:, 0].reshape(6, -1)
    near = np.ones_like(logits, dtype=bool)
    if window:
        rows, cols = np.divmod(np.arange(64), 8)
        pr, pc = np.divmod(logits.argmax(1), 8)
        near = (np.abs(rows[None] - pr[:, None]) <= window) & (np.abs(cols[None] - pc[:, None]) <= window)
        assert not near.all()
        np.testing.assert_array_equal(res["near"].numpy(), near)
    else:
        assert "near" not in res
    p = np.where(near, np.exp(logits - logits.max(1, keepdims=True)), 0.0)
    p /= p.sum(1, keepdims=True)
    j = np.arange(8) * 4 + 1.5
    uu, vv = np.meshgrid(j, j)
    loc_u = uu.ravel()[None] + 4 * out[:, 1].reshape(6, -1)
    loc_v = vv.ravel()[None] + 4 * out[:, 2].reshape(6, -1)
    want = np.stack([(p * loc_u).sum(1), (p * loc_v).sum(1)], -1)
    np.testing.assert_allclose(res["pixel"].detach().numpy(), want, rtol=1e-5, atol=1e-4)


def test_cells_head_estimate_is_the_probability_weighted_cell_centre():
    arch = Architecture(head="cells", width=8, depth=(1,), stem="conv", stem_stride=2, image_size=32, n_classes=4)
    model = build_model(arch)
    centres = np.array([[1.0, 2.0], [10.0, 3.0], [5.0, 30.0], [20.0, 20.0]])
    model.set_cells(centres)
    f = torch.randn(3, 8, 16, 16)
    out = model.head(f)
    logits = out["logits"].detach().numpy()
    p = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    np.testing.assert_allclose(out["pixel"].detach().numpy(), p @ centres, rtol=1e-5)


def test_every_preset_runs_on_a_batch_and_gives_pixels():
    for name, spec in PRESETS.items():
        arch = Architecture(**spec, image_size=64, n_classes=7 if spec["head"] == "cells" else 0, heading=True)
        model = build_model(arch).eval()
        with torch.inference_mode():
            out = model(torch.zeros(3, 64, 64, 3, dtype=torch.uint8))
        assert out["pixel"].shape == (3, 2), name
        assert out["heading"].shape == (3, 2), name


def test_same_seed_same_initial_weights_other_seed_differs():
    arch = Architecture(**PRESETS["default"], image_size=64)
    a, b, c = build_model(arch, 1), build_model(arch, 1), build_model(arch, 2)
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k])
    assert any(not torch.equal(v, c.state_dict()[k]) for k, v in a.state_dict().items() if v.is_floating_point())


def test_flops_of_a_single_patch_stem_and_block_match_the_formula():
    arch = Architecture(head="regress", width=8, depth=(1,), stem="patch", stem_stride=4, image_size=32)
    # stem 4x4x3 -> 8 on 8x8; two 3x3 8->8 convs on 8x8; linear 8 -> 2.
    want = 2 * (64 * 8 * 48 + 2 * 64 * 8 * 72 + 2 * 8)
    assert flops_per_image(arch) == want


def test_resolve_architecture_presets_custom_and_errors():
    a = resolve_architecture(ModelConfig(preset="paper"), 64, 100)
    assert (a.head, a.depth, a.n_classes, a.stem) == ("cells", (2, 2, 2, 2), 100, "resnet")
    c = resolve_architecture(
        ModelConfig(preset="custom", head="regress", width=12, depth=[1, 2], stem="patch", stem_stride=2), 64, 5
    )
    assert (c.head, c.width, c.depth, c.stride, c.n_classes) == ("regress", 12, (1, 2), 4, 0)
    with pytest.raises(ConfigError, match="model.head: 'cells' needs"):
        resolve_architecture(ModelConfig(preset="paper"), 64, 0)
    with pytest.raises(ConfigError, match="model.stem_stride"):
        resolve_architecture(ModelConfig(preset="custom", stem="resnet", stem_stride=2), 64, 0)
    with pytest.raises(ConfigError, match="divisible by 32"):
        resolve_architecture(ModelConfig(preset="custom", depth=[1, 1, 1, 1, 1], stem_stride=2), 48, 0)
    with pytest.raises(Exception, match="preset"):
        ModelConfig(preset="huge")
    with pytest.raises(Exception, match="head"):
        ModelConfig(head="segment")


def test_model_directory_round_trip_gives_identical_outputs(tmp_path):
    arch = Architecture(head="heatmap", width=8, depth=(1,), stem="patch", stem_stride=4, image_size=32)
    model = build_model(arch, seed=5)
    model.set_normalization([10, 20, 30], [2, 3, 4])
    save_model_dir(tmp_path, model, _meta())
    loaded, meta = load_model_dir(tmp_path)
    assert meta["format_version"] == FORMAT_VERSION
    x = torch.randint(0, 256, (4, 32, 32, 3), dtype=torch.uint8)
    with torch.inference_mode():
        np.testing.assert_array_equal(model.eval()(x)["pixel"].numpy(), loaded(x)["pixel"].numpy())


class _Evil:
    def __reduce__(self):
        return (print, ("this would run code",))


def _saved(tmp_path):
    arch = Architecture(head="heatmap", width=8, depth=(1,), stem="patch", stem_stride=4, image_size=32)
    save_model_dir(tmp_path, build_model(arch), _meta())
    return tmp_path


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_loading_rejects_a_pickled_object(tmp_path):
    d = _saved(tmp_path)
    state = torch.load(d / "model.pt", weights_only=True)
    state["evil"] = _Evil()
    torch.save(state, d / "model.pt")
    with pytest.raises(ModelError, match="refused, the file holds more than tensors"):
        load_model_dir(d)
    (d / "model.pt").write_bytes(pickle.dumps(_Evil()))
    with pytest.raises(ModelError, match="model.pt"):
        load_model_dir(d)


def test_loading_rejects_incomplete_newer_and_mismatched_directories(tmp_path):
    (tmp_path / "a").mkdir()
    d = _saved(tmp_path / "a")
    (d / "model.pt").unlink()
    with pytest.raises(ModelError, match="incomplete model directory, model.pt missing"):
        load_model_dir(d)
    (tmp_path / "b").mkdir()
    d = _saved(tmp_path / "b")
    meta = json.loads((d / "model.json").read_text())
    meta["format_version"] = FORMAT_VERSION + 1
    (d / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelError, match=f"format_version {FORMAT_VERSION + 1} is newer"):
        load_model_dir(d)
    meta["format_version"] = FORMAT_VERSION
    meta["architecture"]["width"] = 16
    (d / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="weights do not match the architecture"):
        load_model_dir(d)
    (d / "model.json").write_text("{not json")
    with pytest.raises(ModelError, match="not valid JSON"):
        load_model_dir(d)
    with pytest.raises(ModelError, match="model directory not found"):
        load_model_dir(tmp_path / "nope")

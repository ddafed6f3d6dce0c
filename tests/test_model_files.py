"""A model directory's files are checked before anything is built or loaded (issue 33).

model.json by schema (strict where loading reads, tolerant of informational keys), the
architecture's memory by arithmetic, model.pt's archive by its members' sizes; and a
hypothesis fuzzer of model.json (derandomized, 200 examples)."""

from __future__ import annotations

import copy
import json
import math
import os
import zipfile
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from percopt_cli.core.errors import ModelError
from percopt_cli.perception.model import Architecture, build_model, load_model_dir, read_model_meta, save_model_dir
from percopt_cli.perception.modelfile import build_bytes, check_fits, state_elements

ARCH = Architecture(head="heatmap", width=4, depth=(1, 1), stem="conv", stem_stride=2, image_size=16, window=1)
META = {"camera": {"size": 16, "center": [0.0, 0.0], "extent": 2.0},
        "normalization": {"mean": [80.0, 110.0, 70.0], "std": [20.0, 21.0, 29.0], "units": "grey levels"},
        "eps_hat": {"eps_hat_m": 0.05, "value": 0.05, "delta": 0.1, "n_calibration": 15},
        "eps_hat_levels": {"0.1": {"delta": 0.1, "eps_hat_m": 0.05}, "0.01": {"delta": 0.01, "eps_hat_m": None}},
        "metrics": {"calibration": {"n": 15, "max_m": 0.06}},
        "training": {"wall_s": 12.5}, "percopt_version": "0.1.0"}


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("m") / "model"
    d.mkdir()
    save_model_dir(d, build_model(ARCH), copy.deepcopy(META))
    return d


def with_meta(src: Path, dst: Path, edit) -> Path:
    dst.mkdir()
    (dst / "model.pt").write_bytes((src / "model.pt").read_bytes())
    meta = json.loads((src / "model.json").read_text())
    edit(meta)
    (dst / "model.json").write_text(json.dumps(meta))
    return dst


@pytest.mark.parametrize("arch", [
    ARCH,
    Architecture(head="cells", width=16, depth=(2, 2, 2, 2), stem="resnet", stem_stride=4, heading=True,
                 image_size=64, n_classes=7),
    Architecture(head="regress", width=5, depth=(1, 3), stem="patch", stem_stride=4, image_size=32),
    Architecture(head="heatmap", width=3, depth=(2,), stem="conv", stem_stride=1, heading=True, image_size=8),
])
def test_the_arithmetic_state_count_equals_the_built_networks(arch):
    sd = build_model(arch).state_dict()
    floats = sum(v.numel() for v in sd.values() if v.dtype.is_floating_point)
    ints = sum(v.numel() for v in sd.values() if not v.dtype.is_floating_point)
    assert state_elements(arch) == (floats, ints)


def test_a_model_with_extra_and_fewer_informational_keys_loads(model_dir, tmp_path):
    def edit(m):
        m.pop("training")
        m.pop("percopt_version")
        m["budget_capped"] = True  # a field a later percopt train adds
        m["camera"]["note"] = "informational"

    d = with_meta(model_dir, tmp_path / "m", edit)
    model, meta = load_model_dir(d)
    assert meta["budget_capped"] is True and model.arch == ARCH


@pytest.mark.parametrize("path, value, line", [
    (("camera", "extent"), math.nan, "camera.extent: must be a finite number (got nan)"),
    (("camera", "extent"), -1.0, "camera.extent: Input should be greater than 0 (got -1.0)"),
    (("architecture", "width"), 10**6, "architecture.width: Input should be less than or equal to 4096 (got 1000000)"),
    (("architecture", "depth"), [1] * 10_000, "architecture.depth: List should have at most 8 items"),
    (("normalization", "std"), [1.0, 0.0, 1.0], "normalization.std[1]: Input should be greater than 0 (got 0.0)"),
    (("eps_hat", "eps_hat_m"), math.inf, "eps_hat.eps_hat_m: must be a finite number (got inf)"),
    (("architecture", "width"), "8", "architecture.width: Input should be a valid integer (got 8)"),
])
def test_a_bad_field_is_one_line_naming_it(path, value, line, model_dir, tmp_path):
    def edit(m):
        m[path[0]][path[1]] = value

    d = with_meta(model_dir, tmp_path / "m", edit)
    with pytest.raises(ModelError) as e:
        read_model_meta(d)
    assert e.value.problems[0].startswith(f"{d / 'model.json'}: {line}"), e.value.problems
    assert len(e.value.problems) <= 21


def test_the_cli_says_one_line_for_a_nan_extent_instead_of_eps_nan(model_dir, tmp_path):
    from typer.testing import CliRunner

    from percopt_cli.cli.main import app

    d = with_meta(model_dir, tmp_path / "m", lambda m: m["camera"].__setitem__("extent", math.nan))
    res = CliRunner().invoke(app, ["evaluate", str(d)], catch_exceptions=False)
    assert res.exit_code == 2
    assert res.stderr.strip().splitlines() == [f"error: {d}/model.json: camera.extent: must be a finite number "
                                               "(got nan); retrain the model"], res.stderr


def test_an_architecture_that_cannot_fit_is_refused_before_building():
    huge = Architecture(head="heatmap", width=4096, depth=(64,) * 8, stem="conv", stem_stride=1, image_size=4096,
                        window=4)
    assert build_bytes(huge) > 2**50  # the (h w)^2 window mask alone: 4096^4 bytes
    with pytest.raises(ModelError, match=r"needs about .* of memory to build \(1.0 GiB available\)"):
        check_fits(huge, Path("m/model.json"), available=2**30)
    check_fits(ARCH, Path("m/model.json"), available=2**30)


def test_a_compressed_bomb_in_model_pt_is_refused_after_reading_its_budget(model_dir, tmp_path):
    d = with_meta(model_dir, tmp_path / "m", lambda m: None)
    with zipfile.ZipFile(d / "model.pt", "a", compression=zipfile.ZIP_DEFLATED) as zf, \
            zf.open("model/data/99", "w", force_zip64=True) as fh:
        block = bytes(1 << 20)
        for _ in range(64):  # 64 MiB of zeros in ~64 KB: past the tiny network's 16 MB budget
            fh.write(block)
    assert os.path.getsize(d / "model.pt") < 1 << 20
    with pytest.raises(ModelError, match=r"expand(s past| to more than) [0-9,]+ bytes, far more than the architecture.s weights"):
        load_model_dir(d)


def test_a_model_pt_that_is_no_zip_is_one_line(model_dir, tmp_path):
    d = with_meta(model_dir, tmp_path / "m", lambda m: None)
    (d / "model.pt").write_bytes(b"\x80\x02not a zip")
    with pytest.raises(ModelError, match="model.pt: not a torch weights archive"):
        load_model_dir(d)


# ---------------------------------------------------------------------------- fuzzer

VALUES = [None, True, 0, -1, 1, 2**40, 0.5, -0.5, math.nan, math.inf, -math.inf, 1e308, "", "x", [], {}, [1, 2],
          [0.0, 0.0, 0.0], {"k": 1}, "\x1b[31m"]


def _paths(tree, prefix=()):
    out = [prefix]
    if isinstance(tree, dict):
        for k, v in tree.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            out += _paths(v, prefix + (i,))
    return out


BASE = {"format_version": 1, "architecture": ARCH.to_dict(), **copy.deepcopy(META)}
PATHS = [p for p in _paths(BASE) if p]
STATS = {"loaded": 0, "refused": 0}


@st.composite
def meta_mutants(draw):
    meta = copy.deepcopy(BASE)
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(PATHS))
        parent = meta
        try:
            for p in path[:-1]:
                parent = parent[p]
            if draw(st.booleans()) and isinstance(parent, dict):
                parent.pop(path[-1], None)
            else:
                parent[path[-1]] = draw(st.sampled_from(VALUES))
        except (KeyError, IndexError, TypeError):
            continue  # an earlier mutation removed or replaced the parent
    return meta


@settings(max_examples=200, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck), phases=[Phase.explicit, Phase.generate])
@given(meta_mutants())
def test_every_model_json_mutant_loads_or_is_refused_with_lines(model_dir, tmp_path_factory, meta):
    d = tmp_path_factory.mktemp("f") / "m"
    d.mkdir()
    os.link(model_dir / "model.pt", d / "model.pt")
    (d / "model.json").write_text(json.dumps(meta))
    try:
        model, got = load_model_dir(d)
    except ModelError as exc:
        assert exc.problems and all(p.strip() and "\n" not in p for p in exc.problems)
        assert len(exc.problems) <= 21
        STATS["refused"] += 1
        return
    # loaded: what loading read is finite and the network is the one the file describes
    cam = got["camera"]
    assert math.isfinite(cam["extent"]) and cam["extent"] > 0 and all(math.isfinite(c) for c in cam["center"])
    assert torch.isfinite(model.std).all() and (model.std > 0).all()
    assert model.arch == Architecture.from_dict(got["architecture"])
    STATS["loaded"] += 1


def test_the_model_json_fuzzer_tried_both_outcomes():
    if not any(STATS.values()):
        return  # deselected
    assert STATS["loaded"] >= 5 and STATS["refused"] >= 50, STATS

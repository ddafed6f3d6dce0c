"""A dataset's manifest.json checked field by field; --verify checks what train reads (issue 33).

The issue's examples (``shards[0].n = "abc"``, a two-number ``image_shape``, a camera
without ``size``, malformed ``cells``) and a hypothesis fuzzer of manifests
(derandomized, 200 examples): each mutant is read or refused with lines, never a traceback,
and what is read opens and reads the shapes the manifest states."""

from __future__ import annotations

import copy
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from percopt_cli.cli.main import app
from percopt_cli.core.config import load_config
from percopt_cli.core.errors import DataError
from percopt_cli.io.dataset import open_dataset, verify_dataset, write_dataset

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.yaml"


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A 20-image dataset of 16-px images in 3 shards."""
    cfg = load_config(PAPER, ["dataset.shard_size=8", "dataset.chunk_size=8", "camera.size=16"])
    out = tmp_path_factory.mktemp("ds") / "d"
    write_dataset(cfg, out, n=20, workers=1)
    return out


def copy_with(src: Path, dst: Path, edit) -> Path:
    """``src`` with its shard files hard-linked and an edited manifest."""
    dst.mkdir(parents=True)
    for f in src.iterdir():
        if f.name != "manifest.json":
            os.link(f, dst / f.name)
    m = json.loads((src / "manifest.json").read_text())
    edit(m)
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst


def _set(path, value):
    def edit(m):
        d = m
        for p in path[:-1]:
            d = d[p]
        if value is KeyError:
            del d[path[-1]]
        else:
            d[path[-1]] = value
    return edit


EXAMPLES = {
    "shards[0].n is 'abc'": (_set(("shards", 0, "n"), "abc"), "shards[0].n: Input should be a valid integer (got abc)"),
    "a two-number image_shape": (_set(("image_shape",), [16, 16]), "image_shape[2]: missing"),
    "a camera without size": (_set(("camera", "size"), KeyError), "camera.size: missing"),
    "cells.index not pairs": (_set(("cells", "index"), [[1, 2, 3]]), "cells.index[0]: Tuple should have at most 2 items"),
    "cells.index outside the grid": (_set(("cells", "index", 0), [99, 0]), "lies outside the 20 x 20 grid"),
    "cells.centres missing": (_set(("cells", "centres"), KeyError), "cells.centres: missing"),
    "a nan extent": (_set(("camera", "extent"), math.nan), "camera.extent: must be a finite number"),
    "a shard file outside the directory": (_set(("shards", 0, "images"), "../../etc/passwd"),
                                           "must be a plain file name in the dataset directory"),
    "shards that do not tile n": (_set(("n",), 21), "the shards hold 20 images but n is 21"),
}


@pytest.mark.parametrize("name", list(EXAMPLES))
def test_each_malformed_manifest_is_lines_in_train_and_verify(name, small, tmp_path):
    edit, line = EXAMPLES[name]
    d = copy_with(small, tmp_path / "d", edit)
    for read in (open_dataset, verify_dataset):
        with pytest.raises(DataError) as e:
            read(d)
        assert any(line in p for p in e.value.problems), (name, e.value.problems)
    res = CliRunner().invoke(app, ["gen-data", "--verify", str(d)], catch_exceptions=False)
    assert res.exit_code == 2 and line in res.stderr and "Traceback" not in res.stderr, res.stderr
    res = CliRunner().invoke(app, ["train", str(PAPER), "--data", str(d), "--out", str(tmp_path / "m"), "--epochs",
                                   "1", "--quiet"], catch_exceptions=False)
    assert res.exit_code == 2 and line in res.stderr, res.stderr
    assert not (tmp_path / "m").exists()


def test_a_huge_error_list_is_capped(small, tmp_path):
    d = copy_with(small, tmp_path / "d", _set(("cells", "centres"), [["x", "y"]] * 5000))
    with pytest.raises(DataError) as e:
        open_dataset(d)
    assert len(e.value.problems) == 22 and "and 9,9" in e.value.problems[-2], e.value.problems[-3:]


def test_verify_checks_the_shard_contents_train_reads(small, tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    for f in small.iterdir():
        (d / f.name).write_bytes(f.read_bytes())
    verify_dataset(d)
    m = json.loads((d / "manifest.json").read_text())
    states = np.load(d / "states-00000.npy")
    states[0, 0] = np.nan
    np.save(d / "states-00000.npy", states)
    import hashlib
    m["shards"][0]["sha256"]["states"] = hashlib.sha256((d / "states-00000.npy").read_bytes()).hexdigest()
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DataError, match="1 states are not finite"):
        verify_dataset(d)


# ---------------------------------------------------------------------------- fuzzer

VALUES = [None, True, 0, -1, 1, 3, 2**40, 0.5, math.nan, math.inf, -math.inf, "", "abc", "a" * 64, [], {}, [1, 2],
          [16, 16, 3], [[0, 0]], {"k": 1}, "../x"]
STATS = {"read": 0, "refused": 0}


def _paths(tree, prefix=()):
    out = [prefix]
    if isinstance(tree, dict):
        for k, v in tree.items():
            if k != "config":  # the config is checked by its own schema when used
                out += _paths(v, prefix + (k,))
    elif isinstance(tree, list):
        for i, v in enumerate(tree[:3]):
            out += _paths(v, prefix + (i,))
    return out


@pytest.fixture(scope="module")
def base_manifest(small):
    return json.loads((small / "manifest.json").read_text())


@st.composite
def edits(draw):
    return [(draw(st.integers(0, 10**6)), draw(st.booleans()), draw(st.sampled_from(VALUES)))
            for _ in range(draw(st.integers(1, 3)))]


@settings(max_examples=200, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck), phases=[Phase.explicit, Phase.generate])
@given(edits())
def test_every_manifest_mutant_is_read_or_refused_with_lines(small, base_manifest, tmp_path_factory, ops):
    m = copy.deepcopy(base_manifest)
    for pick, delete, value in ops:
        paths = [p for p in _paths(m) if p]
        path = paths[pick % len(paths)]
        parent = m
        for p in path[:-1]:
            parent = parent[p]
        if delete and isinstance(parent, dict):
            del parent[path[-1]]
        else:
            parent[path[-1]] = copy.deepcopy(value)
    d = copy_with(small, tmp_path_factory.mktemp("f") / "d", lambda x: (x.clear(), x.update(m)))
    try:
        ds = open_dataset(d)
    except DataError as exc:
        assert exc.problems and all(p.strip() and "\n" not in p for p in exc.problems)
        assert len(exc.problems) <= 22
        STATS["refused"] += 1
        return
    images, states, cells = ds.read(np.arange(ds.n))
    assert images.shape == (ds.n, *ds.image_shape) and states.shape == (ds.n, 3) and cells.shape == (ds.n,)
    assert ds.cells.n_classes == ds.manifest.n_classes
    STATS["read"] += 1


def test_the_manifest_fuzzer_tried_both_outcomes():
    if not any(STATS.values()):
        return  # deselected
    assert STATS["read"] >= 5 and STATS["refused"] >= 50, STATS

"""perception/sources.py: fresh batches are a pure function of (seed, step), held-out sets are fixed, prefetching
changes nothing, the hard share renders the hard-case effects, and a model's data config round-trips."""

from __future__ import annotations

import numpy as np
import pytest

from percopt_cli.core.config import load_config
from percopt_cli.perception.sources import (
    DatasetSource,
    FreshSource,
    Prefetcher,
    Sampler,
    config_from_meta,
    data_config,
    stream,
)

SMALL = ["dataset.n=256", "train.batch_size=32", "train.calibration=200", "train.max_test=100",
         "render.difficulty=realistic"]


def _cfg(extra=()):
    from conftest import CONFIG

    return load_config(CONFIG, [*SMALL, *extra])


@pytest.fixture(scope="module")
def src():
    return FreshSource(_cfg())


def test_a_fresh_batch_is_a_function_of_seed_and_step_only(src):
    a, b = src.batch(0, 3), src.batch(0, 3)
    assert np.array_equal(a.images, b.images) and np.array_equal(a.states, b.states)
    c = src.batch(1, 3)  # another step: other states and images
    assert not np.array_equal(a.states, c.states)
    assert src.steps_per_epoch == 256 // 32 and a.images.shape == (32, 64, 64, 3)
    other = FreshSource(_cfg()).batch(0, 3)  # a new source (a resumed run) draws the same
    assert np.array_equal(other.images, a.images)
    seeded = FreshSource(_cfg().model_copy(update={"seed": 1})).batch(0, 3)
    assert not np.array_equal(seeded.states, a.states)


def test_fresh_states_lie_in_x_tr_and_carry_their_cell_labels(src):
    b = src.batch(0, 0)
    d = src.sampler.scene.road_distance(b.states[:, :2])
    assert (d <= src.sampler.r_tr + 1e-9).all()
    assert np.array_equal(b.labels, src.cells.label(b.states[:, :2]))
    # a float32 state as a dataset stores it: the label is that of the stored value
    assert np.array_equal(b.states, b.states.astype(np.float32).astype(np.float64))


def test_held_out_sets_are_fixed_sized_and_distinct(src):
    cal = list(src.held_out("calibration"))
    again = list(src.held_out("calibration"))
    assert sum(len(b.images) for b in cal) == 200
    assert all(np.array_equal(x.images, y.images) for x, y in zip(cal, again, strict=True))
    test = np.concatenate([b.states for b in src.held_out("test")])
    assert test.shape == (100, 3)
    train_states = np.concatenate([src.batch(0, b).states for b in range(src.steps_per_epoch)])
    cal_states = np.concatenate([b.states for b in cal])
    assert not np.isin(test[:, 0], train_states[:, 0]).any()  # no held-out state is a training state
    assert not np.isin(test[:, 0], cal_states[:, 0]).any()


def test_the_hard_share_renders_the_hard_effects_and_only_effects_the_scene_has():
    plain = FreshSource(_cfg(["train.fresh.hard_share=0"]))
    hard = FreshSource(_cfg(["train.fresh.hard_share=0.5"]))
    assert hard.n_hard == 16 and plain.n_hard == 0
    a, b = plain.batch(0, 1), hard.batch(0, 1)
    assert np.array_equal(a.states, b.states)  # the same states ...
    assert not np.array_equal(a.images[:16], b.images[:16])  # ... the first half drawn with more occluders
    assert hard.hard.renderer.effect_params["occlusion"]["bridges"] == 0.3
    assert hard.hard.renderer.effect_params["occlusion"]["cover"] == plain.sampler.renderer.effect_params[
        "occlusion"]["cover"]  # merged over the scene's parameters
    off = FreshSource(_cfg(["train.fresh.hard_share=0.5", "render.effects.occlusion=false"]))
    assert "occlusion" not in off.hard.renderer.effect_names  # never switched on by the hard mix


def test_a_bad_hard_effect_is_one_config_line():
    from percopt_cli.core.errors import ConfigError

    with pytest.raises(ConfigError) as exc:
        FreshSource(_cfg(["train.fresh.hard_effects={occlusion: {bridges: 2.0}}"]))
    assert list(exc.value.problems) == [
        "train.fresh.hard_effects.occlusion.bridges: must be in [0.0, 1.0] (got 2.0)"]


def test_prefetching_returns_exactly_the_direct_batches(src):
    with Prefetcher(src, depth=3) as feed:
        got = [feed.get(e, b) for e, b in [(0, 6), (0, 7), (1, 0), (1, 1), (0, 2)]]  # a wrap and a jump back
    for (e, b), batch in zip([(0, 6), (0, 7), (1, 0), (1, 1), (0, 2)], got, strict=True):
        assert np.array_equal(batch.images, src.batch(e, b).images)


def test_a_stream_depends_on_its_key_and_root():
    s = Sampler(_cfg())
    a = np.concatenate([b.states for b in stream(s, 1500, 0, 7)])
    assert a.shape == (1500, 3)
    assert np.array_equal(a, np.concatenate([b.states for b in stream(s, 1500, 0, 7)]))
    assert not np.array_equal(a[:100], np.concatenate([b.states for b in stream(s, 100, 1, 7)]))


def test_the_data_config_round_trips_through_model_json(src):
    import json

    meta = {"data_config": json.loads(json.dumps(data_config(src.cfg))), "training": {"seed": 3}}
    cfg = config_from_meta(meta)
    assert data_config(cfg) == data_config(src.cfg) and cfg.seed == 3
    from percopt_cli.core.errors import ModelError

    with pytest.raises(ModelError, match="no data_config"):
        config_from_meta({}, "m/model.json")


def test_dataset_source_reads_the_split(tiny_dataset):
    from percopt_cli.io.dataset import open_dataset

    ds = open_dataset(tiny_dataset)
    cfg = load_config(None, ["train.batch_size=16", "train.split=[0.1, 0.2, 0.1]"])
    s = DatasetSource(ds, cfg)
    b = s.batch(0, 0)
    idx = s.split.train
    assert b.images.shape == (16, 64, 64, 3) and np.isin(b.states[:, 0], ds.states()[idx, 0]).all()
    assert sum(len(x.images) for x in s.held_out("calibration")) == s.split.calibration.size == 60

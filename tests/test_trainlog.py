"""train.mcap (io/trainlog.py): every curve a protobuf double that Foxglove plots, read back independently."""

from __future__ import annotations

import math

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from percopt_cli.io.trainlog import write_train_log

HISTORY = {
    "loss": [{"epoch": 0, "step": 1, "loss": 2.5, "lr": 1e-4}, {"epoch": 0, "step": 50, "loss": 0.75, "lr": 3e-3}],
    "val": [{"epoch": 0, "step": 50, "n": 200, "mean_m": 0.01, "mean_px": 0.32, "max_px": 1.5},
            {"epoch": 1, "step": 100, "n": 200, "mean_m": 0.005, "mean_px": 0.16}],  # max_px missing: NaN
}


def _read(path):
    out = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        classes = {}
        for sid, schema in reader.get_summary().schemas.items():
            assert schema.encoding == "protobuf"
            pool = descriptor_pool.DescriptorPool()
            for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                pool.Add(fd)
            classes[sid] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        for schema, channel, msg in reader.iter_messages():
            assert channel.message_encoding == "protobuf"
            out.setdefault(channel.topic, []).append((msg.log_time, classes[schema.id].FromString(msg.data)))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    return out, meta


def test_training_curves_are_plottable_doubles_read_back_independently(tmp_path):
    path = write_train_log(tmp_path / "train.mcap", HISTORY, metadata={"dataset_manifest_hash": "ab" * 32,
                                                                       "architecture": {"head": "cells"}})
    topics, meta = _read(path)
    assert set(topics) == {"/train/loss", "/val/error"}
    loss = topics["/train/loss"]
    assert [t for t, _ in loss] == [1_000_000_000, 50_000_000_000]  # step s at s seconds
    assert [m.loss for _, m in loss] == [2.5, 0.75] and [m.lr for _, m in loss] == [1e-4, 3e-3]
    val = topics["/val/error"]
    assert [m.mean_px for _, m in val] == [0.32, 0.16] and val[0][1].max_px == 1.5 and math.isnan(val[1][1].max_px)
    assert meta["percopt"]["dataset_manifest_hash"] == "ab" * 32
    assert meta["percopt"]["architecture"] == '{"head": "cells"}'


def test_the_same_history_gives_the_same_bytes(tmp_path):
    a = write_train_log(tmp_path / "a.mcap", HISTORY).read_bytes()
    b = write_train_log(tmp_path / "b.mcap", HISTORY).read_bytes()
    assert a == b
    other = {"loss": HISTORY["loss"][:1], "val": HISTORY["val"]}
    assert write_train_log(tmp_path / "c.mcap", other).read_bytes() != a

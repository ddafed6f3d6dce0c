"""train.mcap: the training curves as protobuf records that Foxglove's Plot panel plots.

:func:`write_train_log` takes the trainer's ``history`` -- a dict of lists of flat records,
each with a ``step`` (``{"loss": [{"epoch", "step", "loss", "lr"}, ...], "val": [{"epoch",
"step", "n", "mean_m", ...}, ...]}``) -- and writes one topic per list:

=========  ===========================  =============================================
list       topic                        schema
=========  ===========================  =============================================
``loss``   ``/train/loss``              ``percopt.train.Loss``: one double per key
``val``    ``/val/error``               ``percopt.train.Val``: one double per key
other      ``/train/<name>``            ``percopt.train.<Name>``
=========  ===========================  =============================================

Every numeric key of a list's records becomes a ``double`` field (in the order the keys
first appear), so ``/train/loss.loss`` and ``/val/error.mean_px`` plot, and whatever the
trainer logs later plots too; a missing or non-numeric value is NaN. Step ``s`` is logged
at ``s`` seconds after the Unix epoch (fixed: the same history gives the same bytes).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema

from percopt_cli import __version__
from percopt_cli.core.atomic import atomic_file
from percopt_cli.io.records import curve_message_class

__all__ = ["TOPICS", "write_train_log", "curve_fields"]

#: history list -> topic (other lists: ``/train/<name>``).
TOPICS = {"loss": "/train/loss", "val": "/val/error"}


def _number(v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return math.nan
    return float(v)


_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


def curve_fields(records: Sequence[Mapping[str, Any]]) -> list[str]:
    """The numeric keys of a list of records that can name a protobuf field, in the order they first appear."""
    seen: dict[str, None] = {}
    for rec in records:
        for key, value in rec.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool) and _NAME.match(str(key)):
                seen.setdefault(str(key), None)
    return list(seen)


def train_log_metadata(result: Any, dataset: Any = None) -> dict[str, Any]:
    """The ``percopt`` metadata of a training's train.mcap: its architecture and what it trained on."""
    meta: dict[str, Any] = {"architecture": result.architecture.to_dict(),
                            "training_data": "dataset" if dataset is not None else "fresh images"}
    if dataset is not None:
        meta["dataset_manifest_hash"] = dataset.manifest_hash
    return meta


def write_train_log(path: str | Path, history: Mapping[str, Sequence[Mapping[str, Any]]], *,
                    metadata: Mapping[str, Any] | None = None) -> Path:
    """Write ``history`` to ``path`` (atomically); ``metadata`` goes, as JSON strings, into a
    ``percopt`` metadata record (e.g. ``architecture``, ``dataset_manifest_hash``)."""
    path = Path(path)
    lists = {name: list(records) for name, records in history.items() if records}
    with atomic_file(path) as tmp, open(tmp, "wb") as fh:
        w = McapWriter(fh, compression=CompressionType.ZSTD, enable_crcs=True, enable_data_crcs=True)
        w.start(profile="", library=f"percopt {__version__}")
        meta = {"version": __version__}
        meta.update({k: v if isinstance(v, str) else json.dumps(v, sort_keys=True) for k, v in (metadata or {}).items()})
        w.add_metadata("percopt", meta)
        out = []
        for order, (name, records) in enumerate(lists.items()):
            fields = curve_fields(records)
            cls = curve_message_class(name.capitalize(), fields)
            channel = w.register_channel(TOPICS.get(name, f"/train/{name}"), "protobuf", register_schema(w, cls))
            for rec in records:
                msg = cls(**{f: _number(rec.get(f)) for f in fields})
                out.append((int(rec.get("step", 0)), order, channel, msg.SerializeToString()))
        for seq, (step, _, channel, data) in enumerate(sorted(out, key=lambda r: (r[0], r[1]))):
            ns = step * 1_000_000_000
            w.add_message(channel, log_time=ns, publish_time=ns, sequence=seq, data=data)
        w.finish()
    return path

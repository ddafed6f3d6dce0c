"""``train.mcap``: the training curves of a run (``/train/loss`` and ``/val/error``), reproducible bytes."""

from __future__ import annotations

import json
from pathlib import Path

from percopt_cli import __version__
from percopt_cli.core.atomic import atomic_file

__all__ = ["write_train_mcap"]


def _flat_schema(title: str, fields: dict[str, str]) -> bytes:
    return json.dumps({
        "title": title, "type": "object",
        "properties": {k: {"type": v} for k, v in fields.items()},
    }).encode()


def write_train_mcap(path: Path, history: dict, meta: dict) -> None:
    """Training curves as MCAP: ``/train/loss`` and ``/val/error`` (JSON messages).

    Timestamps are fixed: step ``s`` is logged at ``s`` seconds after the Unix epoch, so
    the same training gives the same bytes.
    """
    from mcap.writer import Writer

    with atomic_file(path) as tmp, open(tmp, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library=f"percopt {__version__}")
        loss_schema = w.register_schema(
            "percopt.TrainLoss", "jsonschema",
            _flat_schema("percopt.TrainLoss", {"epoch": "integer", "step": "integer", "loss": "number", "lr": "number"}),
        )
        val_fields = {"epoch": "integer", "step": "integer", "n": "integer"}
        val_fields.update({f"{s}_{u}": "number" for u in ("m", "px") for s in ("mean", "median", "p95", "p99", "max")})
        val_schema = w.register_schema("percopt.ValError", "jsonschema", _flat_schema("percopt.ValError", val_fields))
        loss_ch = w.register_channel("/train/loss", "json", loss_schema)
        val_ch = w.register_channel("/val/error", "json", val_schema)
        w.add_metadata("percopt", {
            "version": __version__, "architecture": json.dumps(meta.get("architecture", {})),
            "dataset_manifest_hash": str(meta.get("dataset", {}).get("manifest_hash", "")),
        })
        records = [(r["step"], 0, loss_ch, r) for r in history["loss"]]
        records += [(r["step"], 1, val_ch, r) for r in history["val"]]
        for seq, (s, _, ch, rec) in enumerate(sorted(records, key=lambda t: (t[0], t[1]))):
            t = int(s) * 1_000_000_000
            w.add_message(ch, log_time=t, publish_time=t, sequence=seq,
                          data=json.dumps(rec, sort_keys=True).encode())
        w.finish()
